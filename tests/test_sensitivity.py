"""Forward sensitivities under reverse mode (``piezojax.gradients.sensitivity``; ``simulate``'s
``gradient=Auto()`` takes them in the paper mode for at most 4 scalars, or more while scalars x
batch is within the width, ``ForwardSensitivity(max_scalars, width)`` sets the limits): the same
derivatives as the reverse pass in every transformation, the switch at the thresholds, and the
rule of ``Auto`` and of the configuration's gradient keys (``gradients.strategy``).

The closed loop's identities run Euler steps: what they check (the rule, vmap, chunks,
batched and shared parameters, every parameter, every signal, the sampled mode's rule,
``online_metrics``) does not depend on the integrator, and a one-stage step compiles several
times faster than six stages. test_gradients compares the strategies, and the default gradient
with central differences, on the paper's DOPRI5."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from rounding import DERIVATIVE_ULPS, derivative_atol, rounding_atol

from piezojax import (
    ControllerGains,
    LoopParams,
    PaperDisturbance,
    Scenario,
    SimSettings,
    Squdel,
    parameter_set,
    simulate,
    trajectory_metrics,
)
from piezojax.gradients import Auto, ForwardSensitivity, Reverse, sensitivity, strategy
from piezojax.gradients.packing import pack_model
from piezojax.gradients.sensitivity import forward_sensitive
from piezojax.models.params import PHYSICAL_NAMES
from piezojax.sim.loop import prepare


def _toy(x, c, n):
    """A scan with float and int outputs: sum_k sin(x_k * c) over 5 steps, n + 5, and a time
    grid that depends on neither x nor c."""

    def body(s, t):
        return (s[0] + jnp.sum(jnp.sin(x * c * (s[1] + 1))), s[1] + 1), (s[0], 0.1 * t)

    init = (jnp.zeros((), x.dtype), n)
    (total, count), (trace, grid) = jax.lax.scan(body, init, jnp.arange(5.0, dtype=x.dtype))
    return dict(total=total, trace=trace, count=count, grid=grid)


#: the reverse pass: no forward sensitivities at all
REVERSE = Reverse()


def _wrapped(max_scalars, seen, plain=None, **kw):
    """``_toy`` with the custom JVP; ``seen`` records each trace of the forward sensitivities'
    function, ``plain`` each trace of the plain JVP's."""

    def sens(*args):
        seen.append(len(jax.tree.leaves(args)))
        return _toy(*args)

    def jvp_for(live):
        def jvp_fun(*args):
            assert len(live) == len(jax.tree.leaves(args))
            (plain if plain is not None else []).append(len(jax.tree.leaves(args)))
            return _toy(*args)

        return jvp_fun

    return forward_sensitive(_toy, max_scalars, sens, jvp_for=jvp_for, **kw)


@pytest.mark.parametrize("n_x", [1, 3, 4])
def test_toy_gradients_equal_reverse_mode_at_the_threshold(n_x):
    """x has n_x scalars, c one more: the rule uses forward sensitivities while the perturbed
    count is <= 4 (x alone, or x and c up to 4) and the plain JVP beyond, with the same
    gradient either way, also through the float output that is a whole trace."""
    x = jnp.linspace(0.3, 0.9, n_x)
    c = jnp.asarray(1.7)
    n = jnp.asarray(2, jnp.int32)

    def loss(f, x, c):
        out = f(x, c, n)
        return out["total"] + 0.5 * jnp.sum(out["trace"] ** 2)

    for argnums, count in (((0,), n_x), ((0, 1), n_x + 1)):
        seen = []
        got = jax.grad(loss, argnums=tuple(a + 1 for a in argnums))(_wrapped(4, seen), x, c)
        want = jax.grad(loss, argnums=tuple(a + 1 for a in argnums))(_toy, x, c)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(g, w, rtol=1e-12, atol=0)
            assert np.all(np.asarray(w) != 0)
        assert bool(seen) == (count <= 4), (count, seen)


@pytest.mark.slow
def test_toy_width_counts_the_batch_the_rule_sees():
    """With ``max_scalars`` 0 and ``width`` 6, x's 3 scalars take forward sensitivities
    unbatched and in a vmap of 2 (in either order of vmap and grad), not in a vmap of 3 nor in
    nested vmaps of 2 x 2, nor past ``max_entries``; the gradients equal the plain ones."""
    c = jnp.asarray(1.3)
    n = jnp.asarray(1, jnp.int32)

    def loss(f, x):
        out = f(x, c, n)
        return out["total"] + jnp.sum(out["trace"] ** 2)

    def check(run, x, forward, **kw):
        plain = []
        got = run(lambda x: loss(_wrapped(0, [], plain, width=6, **kw), x), x)
        np.testing.assert_allclose(got, run(lambda x: loss(_toy, x), x), rtol=1e-12)
        assert bool(plain) != forward, (x.shape, kw, plain)

    x = jnp.asarray([0.4, 0.7, 0.2])

    def grad(f, x):
        return jax.grad(f)(x)

    check(grad, x, True)
    check(grad, x, False, max_entries=10)  # the trace's Jacobian alone is 5 x 3
    for batch, forward in ((2, True), (3, False)):
        xs = x * jnp.linspace(0.9, 1.1, batch)[:, None]
        check(lambda f, xs: jax.grad(lambda xs: jnp.sum(jax.vmap(f)(xs)))(xs), xs, forward)
        check(lambda f, xs: jax.vmap(jax.grad(f))(xs), xs, forward)
    xss = x * jnp.linspace(0.9, 1.1, 4).reshape(2, 2, 1)
    check(lambda f, xs: jax.vmap(jax.vmap(jax.grad(f)))(xs), xss, False)


def test_toy_forward_mode_vmap_and_hessian():
    """jvp, jacfwd, vmap of grad and the Hessian through the wrapped function equal those of the
    plain one; the int output's tangent is float0 and its value unchanged."""
    x = jnp.asarray([0.4, 0.7])
    c = jnp.asarray(1.3)
    n = jnp.asarray(1, jnp.int32)
    f = _wrapped(4, [])
    out, dout = jax.jvp(lambda x: f(x, c, n), (x,), (jnp.asarray([1.0, -2.0]),))
    ref, dref = jax.jvp(lambda x: _toy(x, c, n), (x,), (jnp.asarray([1.0, -2.0]),))
    assert int(out["count"]) == int(ref["count"]) == 6
    assert dout["count"].dtype == jax.dtypes.float0
    for k in ("total", "trace"):
        np.testing.assert_allclose(out[k], ref[k], rtol=1e-13)
        np.testing.assert_allclose(dout[k], dref[k], rtol=1e-12)

    def loss(g, x):
        return g(x, c, n)["total"]

    np.testing.assert_allclose(
        jax.jacfwd(lambda x: loss(f, x))(x), jax.jacfwd(lambda x: loss(_toy, x))(x), rtol=1e-12
    )
    np.testing.assert_allclose(
        jax.hessian(lambda x: loss(f, x))(x), jax.hessian(lambda x: loss(_toy, x))(x), rtol=1e-12
    )
    xs = jnp.stack([x, 1.1 * x, 0.9 * x])
    batched = jax.vmap(jax.grad(lambda x: loss(f, x)))(xs)
    loop = np.stack([jax.grad(lambda x: loss(_toy, x))(x) for x in xs])
    np.testing.assert_allclose(batched, loop, rtol=1e-12)


def _spy_chunks(monkeypatch, chunk):
    """Set ``sensitivity.CHUNK``; the returned list records each call of ``_in_chunks``."""
    monkeypatch.setattr(sensitivity, "CHUNK", chunk)
    calls, real = [], sensitivity._in_chunks
    monkeypatch.setattr(sensitivity, "_in_chunks", lambda *a: calls.append(a[2]) or real(*a))
    return calls


@pytest.mark.slow
def test_toy_forward_sensitivities_of_a_large_batch_run_in_chunks(monkeypatch):
    """Past ``sensitivity.CHUNK`` members (here 2) the forward sensitivities run as a
    ``lax.map`` over chunks (5 members: two chunks and a remainder of one): grad of the batch,
    vmap of grad and the Hessian equal the plain function's, with per-member and shared c, and
    the grid (which no parameter reaches) through it too."""
    calls = _spy_chunks(monkeypatch, 2)
    xs = jnp.linspace(0.2, 0.9, 10).reshape(5, 2)
    cs = jnp.linspace(0.8, 1.4, 5)
    n = jnp.asarray(1, jnp.int32)
    f = _wrapped(4, [])

    def loss(g, xs, c, c_axis):
        o = jax.vmap(g, in_axes=(0, c_axis, None))(xs, c, n)
        return jnp.sum(o["total"]) + jnp.sum(o["grid"] * o["trace"] ** 2)

    for c, c_axis in ((cs, 0), (cs[0], None)):
        got = jax.grad(loss, (1, 2))(f, xs, c, c_axis)
        want = jax.grad(loss, (1, 2))(_toy, xs, c, c_axis)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(g, w, rtol=1e-12)
    assert calls == [2, 2], calls

    def total(g):
        return lambda x, c: g(x, c, n)["total"]

    got = jax.vmap(jax.grad(total(f), (0, 1)))(xs, cs)
    want = jax.vmap(jax.grad(total(_toy), (0, 1)))(xs, cs)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-12)
    np.testing.assert_allclose(jax.vmap(jax.hessian(total(f)))(xs, cs),
                               jax.vmap(jax.hessian(total(_toy)))(xs, cs), rtol=1e-12)  # fmt: skip
    assert len(calls) == 4, calls
    calls.clear()
    jax.grad(loss, 1)(f, xs[:2], cs[:2], 0)  # within the chunk: the plain path
    assert calls == []


def test_toy_batched_parameters_under_jit_and_vmap():
    """Per-example parameters under vmap of a jitted function (vmap then batches the program,
    custom_jvp inferring which outputs are batched from the primal alone): the grid, which no
    parameter reaches, keeps its shape and gets a zero tangent; the rest equal the plain
    function's."""
    xs = jnp.asarray([[0.4, 0.7], [0.5, 0.6], [0.3, 0.9]])
    cs = jnp.asarray([1.3, 1.1, 0.9])
    n = jnp.asarray(1, jnp.int32)

    def run(f):
        return jax.vmap(jax.jit(f), in_axes=(0, 0, None))

    tangents = (jnp.ones_like(xs), -jnp.ones_like(cs), np.zeros((), jax.dtypes.float0))
    out, dout = jax.jvp(run(_wrapped(4, [])), (xs, cs, n), tangents)
    ref, dref = jax.jvp(run(_toy), (xs, cs, n), tangents)
    for k in ("total", "trace", "grid"):
        assert out[k].shape == ref[k].shape, (k, out[k].shape, ref[k].shape)
        np.testing.assert_allclose(out[k], ref[k], rtol=1e-13)
        np.testing.assert_allclose(dout[k], dref[k], rtol=1e-12, atol=0)

    def loss(f, xs, cs):
        o = run(f)(xs, cs, n)
        return jnp.sum(o["grid"] * o["trace"])

    got = jax.grad(loss, (1, 2))(_wrapped(4, []), xs, cs)
    want = jax.grad(loss, (1, 2))(_toy, xs, cs)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-12)


def _ise(theta, settings, gradient=Auto(), names=("k1", "k2")):  # noqa: B008 (frozen)
    gains = ControllerGains.create(**dict(zip(names, theta, strict=True)))
    params = LoopParams.create(parameter_set(1), controller=gains)
    sc = Scenario.create(Squdel.create(), PaperDisturbance.create(1.0))
    traj = simulate(params, sc, settings, gradient=gradient)
    return trajectory_metrics(traj, params.controller.l)["ise"]


def test_closed_loop_gradient_equals_the_reverse_pass():
    """grad of the ISE w.r.t. (k1, k2) over 1 s: forward sensitivities (the default) against
    the reverse pass (``REVERSE``) and central differences, also under vmap."""
    st = SimSettings(t_end=1.0, method="euler")
    x0 = jnp.asarray([120.0, 100.0])
    grad_rev = jax.jit(jax.grad(lambda x: _ise(x, st, REVERSE)))
    g_fwd = jax.jit(jax.grad(lambda x: _ise(x, st)))(x0)
    g_rev = grad_rev(x0)
    # the same derivative of the same operations in another order: rounding.derivative_atol
    np.testing.assert_allclose(g_fwd, g_rev, rtol=0, atol=derivative_atol(g_rev, st))
    h = 1e-6 * np.abs(np.asarray(x0))
    fd = [(_ise(x0.at[i].add(h[i]), st) - _ise(x0.at[i].add(-h[i]), st)) / (2 * h[i])
          for i in range(2)]  # fmt: skip
    np.testing.assert_allclose(g_fwd, fd, rtol=1e-5)
    xs = x0 * jnp.linspace(0.9, 1.1, 3)[:, None]
    batched = jax.jit(jax.vmap(jax.grad(lambda x: _ise(x, st))))(xs)
    loop = np.stack([grad_rev(x) for x in xs])
    np.testing.assert_allclose(batched, loop, rtol=0, atol=derivative_atol(loop, st))


@pytest.mark.slow
def test_closed_loop_forward_sensitivities_in_chunks(monkeypatch):
    """With ``sensitivity.CHUNK`` = 2, the gradient of the summed ISE over a vmap of 4 gain
    pairs takes the forward sensitivities in two chunks and equals the reverse pass (the toy
    test covers a remainder)."""
    calls = _spy_chunks(monkeypatch, 2)
    st = SimSettings(t_end=0.2, method="euler", save=("t", "e", "u"))
    xs = jnp.asarray([120.0, 100.0]) * jnp.linspace(0.9, 1.1, 4)[:, None]
    got = jax.jit(jax.grad(lambda xs: jnp.sum(jax.vmap(lambda x: _ise(x, st))(xs))))(xs)
    assert calls == [2]
    want = jax.jit(jax.vmap(jax.grad(lambda x: _ise(x, st, REVERSE))))(xs)
    np.testing.assert_allclose(got, want, rtol=0, atol=derivative_atol(want, st))


@pytest.mark.slow  # two compiled Hessians of the loop; the toy's Hessian is in the default suite
def test_closed_loop_hessian_equals_the_reverse_pass():
    """The Hessian of the ISE w.r.t. (k1, k2) over 0.2 s (forward mode over the forward
    sensitivities) equals the reverse pass's."""
    x0 = jnp.asarray([120.0, 100.0])
    short = SimSettings(t_end=0.2)
    want = jax.jit(jax.hessian(lambda x: _ise(x, short, REVERSE)))(x0)
    # second order: the tangent of a tangent, again ~3x the operations (rounding.py)
    tol = rounding_atol(want, short, ulps=4 * DERIVATIVE_ULPS)
    np.testing.assert_allclose(jax.jit(jax.hessian(lambda x: _ise(x, short)))(x0), want, rtol=0,
                               atol=tol)  # fmt: skip


@pytest.mark.slow
def test_closed_loop_gradient_wrt_every_parameter():
    """The gradient w.r.t. every parameter of the loop (33 scalars: forward sensitivities at
    batch 1 by the width rule, at the width of the per-thunk runtime) equals the reverse
    pass's, leaf by leaf."""
    sc = Scenario.create(Squdel.create(), PaperDisturbance.create(1.0))
    st = SimSettings(t_end=0.2, method="euler", save=("t", "e", "u"))
    wide = ForwardSensitivity(width=128)

    def loss(params, gradient):
        traj = simulate(params, sc, st, check=False, gradient=gradient)
        return trajectory_metrics(traj, 0.6)["ise"]

    params = LoopParams.create(parameter_set(1))
    n = sum(np.size(x) for x in jax.tree.leaves(params) if jnp.issubdtype(x.dtype, jnp.inexact))
    plan = strategy.resolve(wide, st)
    assert plan.max_scalars < n <= plan.width
    grad = jax.jit(jax.grad(loss), static_argnums=1)
    got, want = grad(params, wide), grad(params, REVERSE)
    nonzero = 0
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(g, w, rtol=0, atol=derivative_atol(w, st))
        nonzero += int(np.any(np.asarray(w) != 0))
    assert nonzero >= 20


@pytest.mark.slow
def test_closed_loop_gradient_with_batched_gains():
    """Per-scenario (k1, k2) under vmap of a jitted simulation: t and f_ref, which no gain
    reaches, keep their shape, and the ISE gradient (its trapezoid weights come from t) equals
    the reverse pass's."""
    params = LoopParams.create(parameter_set(1))
    sc = Scenario.create(Squdel.create(), PaperDisturbance.create(1.0))
    st = SimSettings(t_end=0.05, method="euler", save=("t", "f_ref", "e", "u"))
    ks = jnp.asarray([[120.0, 100.0], [130.0, 90.0]])

    def traj(k, gradient):
        gains = dataclasses.replace(params.controller, k1=k[0], k2=k[1])
        p = dataclasses.replace(params, controller=gains)
        return simulate(p, sc, st, check=False, gradient=gradient)

    def loss(ks, gradient):
        out = jax.vmap(jax.jit(traj, static_argnums=1), in_axes=(0, None))(ks, gradient)
        for name in st.save:  # the shapes seen under grad (extra axis: jax-ml/jax#16374)
            assert out.signals[name].shape == (2, st.n_steps + 1), name
        return jnp.sum(jax.vmap(lambda t: trajectory_metrics(t, 0.6)["ise"])(out))

    want = jax.grad(loss)(ks, REVERSE)
    assert np.all(np.asarray(want) != 0)
    got = jax.grad(loss)(ks, Auto())
    np.testing.assert_allclose(got, want, rtol=0, atol=derivative_atol(want, st))


def test_pack_model_packs_the_perturbed_constants():
    """``pack_model`` (the reverse pass's scan constants): the LoopModel leaves that the
    perturbed inputs reach go into one vector, the rest stay; unpacking gives ``prepare``'s
    values exactly."""
    params = LoopParams.create(parameter_set(1))
    paths = [jax.tree_util.keystr(k) for k, _ in jax.tree.flatten_with_path(params)[0]]
    want = jax.tree.leaves(prepare(params))

    def live(*names):  # (group, field) pairs -> one bool per leaf of (params,)
        return tuple(any(p == f".{g}.{f}" for g, f in names) for p in paths)

    for names, size in [((), None), ((("controller", "k1"),), None),
                        ((("controller", "k1"), ("controller", "k2")), 2),
                        ((("observer", "theta"), ("plant", "A")), 4),  # K (3) and A
                        (tuple(("plant", n) for n in PHYSICAL_NAMES), 8)]:  # fmt: skip
        packed, unpack = pack_model(prepare, params, live(*names))
        got = jax.tree.leaves(unpack(packed))
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(g, w)
        vector = packed[0] if isinstance(packed, tuple) else None
        assert (None if vector is None else vector.size) == size, names
    # every leaf: every float of the LoopModel in the vector
    packed, _ = pack_model(prepare, params, (True,) * len(paths))
    assert packed[0].size == sum(np.size(w) for w in want) and packed[1] == []


@pytest.mark.slow
def test_closed_loop_reverse_pass_with_batched_and_shared_parameters():
    """Every parameter of the loop, the plants batched (two) and the rest shared, so that the
    packed constants of the reverse pass mix batched and shared entries: its gradient equals
    the forward sensitivities' (the default at this width), leaf by leaf."""
    sc = Scenario.create(Squdel.create(), PaperDisturbance.create(1.0))
    st = SimSettings(t_end=0.05, method="euler", save=("t", "e", "u"))
    base = LoopParams.create(parameter_set(1))
    plants = jax.tree.map(lambda x: x * jnp.asarray([1.0, 1.1]), base.plant)

    def loss(plants, rest, gradient):
        def one(plant):
            traj = simulate(dataclasses.replace(rest, plant=plant), sc, st, check=False,
                            gradient=gradient)  # fmt: skip
            return trajectory_metrics(traj, 0.6)["ise"]

        return jnp.sum(jax.vmap(one)(plants))

    grad = jax.jit(jax.grad(loss, argnums=(0, 1)), static_argnums=2)
    want = grad(plants, base, Auto())
    got = grad(plants, base, REVERSE)
    nonzero = 0
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(g, w, rtol=0, atol=derivative_atol(w, st))
        nonzero += int(np.any(np.asarray(w) != 0))
    assert nonzero >= 20


@pytest.mark.slow
def test_closed_loop_gradient_of_every_saved_signal_with_noise():
    """A loss on every saved signal (the Jacobian of each one is applied), with measurement
    noise: the gradient w.r.t. k1 by forward sensitivities equals the reverse pass's (the
    reverse pass past the threshold is what test_gradients checks, with six scalars)."""
    st = SimSettings(t_end=0.2, method="euler")
    params = LoopParams.create(parameter_set(1))
    sc = Scenario.create(Squdel.create(), PaperDisturbance.create(1.0))

    def loss(k1, noise, gradient):
        p = dataclasses.replace(params, controller=dataclasses.replace(params.controller, k1=k1))
        traj = simulate(p, sc, st, noise=noise, check=False, gradient=gradient)
        return sum(jnp.sum(jnp.sin(s)) for s in traj.signals.values())

    noise = 1e-3 * jnp.cos(jnp.arange(st.n_steps + 1.0))
    k1 = jnp.asarray(120.0)
    grad = jax.jit(jax.grad(loss), static_argnums=2)
    want = grad(k1, noise, REVERSE)
    assert want != 0
    got = grad(k1, noise, Auto())
    np.testing.assert_allclose(got, want, rtol=0, atol=derivative_atol(want, st))


def test_forward_sensitivity_limits_must_be_counts():
    for name in ("max_scalars", "width"):
        for bad in (-1, 1.5, True):
            with pytest.raises(ValueError, match=f"ForwardSensitivity.{name}"):
                ForwardSensitivity(**{name: bad})
    for key in ("forward_sensitivity_max", "forward_sensitivity_width"):
        for bad in (-1, 1.5, True):
            with pytest.raises(ValueError, match=f"simulation.{key}"):
                strategy.from_settings(**{key: bad})
    with pytest.raises(TypeError, match="gradient must be"):
        strategy.resolve("reverse", SimSettings())


@pytest.mark.parametrize("flags, wide", [
    ("", 128),  # XLA's own threshold: the per-thunk runtime
    ("--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000", 8),
    ("--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=0", 128),
])  # fmt: skip
def test_auto_follows_the_mode_and_the_small_loop_kernels(monkeypatch, flags, wide):
    """``Auto``: forward sensitivities for at most 4 scalars or within a width of 128 in the
    paper mode, 8 there with XLA:CPU's small-loop kernels on (read from ``XLA_FLAGS`` when a
    call resolves it), the reverse pass in the sampled mode; each step rematerialised, no
    checkpoints. ``ForwardSensitivity``'s unset limits are Auto's, a set one is kept."""
    monkeypatch.setenv("XLA_FLAGS", flags)
    paper, sampled = SimSettings(), SimSettings(mode="sampled")
    limits = lambda g, s: (lambda p: (p.max_scalars, p.width))(strategy.resolve(g, s))  # noqa: E731
    assert strategy.resolve(Auto(), paper) == strategy.Plan(True, False, 4, wide)
    assert strategy.resolve(Auto(), sampled) == strategy.Plan(True, False, 0, 0)
    assert Auto().resolve(paper, small_loops=True).width == 8
    assert Auto().resolve(paper, small_loops=False).width == 128
    assert limits(Auto(), paper.replace(mode="sampled")) == (0, 0)
    assert limits(ForwardSensitivity(max_scalars=2), sampled) == (2, 0)
    assert limits(ForwardSensitivity(max_scalars=2), paper) == (2, wide)
    assert limits(ForwardSensitivity(width=128), paper) == (4, 128)
    assert strategy.resolve(Reverse(remat=False, checkpoint=True), paper) == strategy.Plan(
        False, True, 0, 0)  # fmt: skip
    stored = strategy.resolve(ForwardSensitivity(fallback=Reverse(remat=False)), paper)
    assert stored == strategy.Plan(False, False, 4, wide)
    assert stored.forward_program() == strategy.Plan(False, False, 4, wide)


def test_the_configuration_keys_build_the_strategy():
    """``[simulation] checkpoint remat_step forward_sensitivity_max forward_sensitivity_width``
    (``strategy.from_settings``): unset, ``Auto()``; ``checkpoint`` the reverse pass whatever
    the limits; both limits 0 the reverse pass; otherwise forward sensitivities with the
    reverse pass of ``remat_step`` beyond them."""
    f = strategy.from_settings
    assert f() == Auto()
    assert f(checkpoint=True, forward_sensitivity_max=8) == Reverse(checkpoint=True)
    assert f(remat_step=False, checkpoint=True) == Reverse(remat=False, checkpoint=True)
    assert f(forward_sensitivity_max=0, forward_sensitivity_width=0) == Reverse()
    assert f(remat_step=False) == ForwardSensitivity(fallback=Reverse(remat=False))
    assert f(forward_sensitivity_max=2) == ForwardSensitivity(max_scalars=2)
    assert f(forward_sensitivity_width=0) == ForwardSensitivity(width=0)


def test_sampled_mode_gradient_takes_the_reverse_pass(monkeypatch):
    """The sampled mode's default gradient w.r.t. k1 is the reverse pass: the sensitivity
    program (the forward-mode variant of the loop) is never traced, and the gradient equals
    the one by forward sensitivities, asked for explicitly."""
    from piezojax.sim import run as sim_run

    st = SimSettings(t_end=0.05, mode="sampled", method="euler", save=("t", "e", "u"))
    params = LoopParams.create(parameter_set(1))
    sc = Scenario.create(Squdel.create(), PaperDisturbance.create(1.0))
    traced = []
    run = sim_run._run

    def spy(*args, plan, **kw):
        traced.append(plan.remat)  # the sensitivity program runs without rematerialisation
        return run(*args, plan=plan, **kw)

    def loss(k1, gradient):
        p = dataclasses.replace(params, controller=dataclasses.replace(params.controller, k1=k1))
        traj = simulate(p, sc, st, check=False, gradient=gradient)
        return trajectory_metrics(traj, 0.6)["ise"]

    k1 = jnp.asarray(120.0)
    monkeypatch.setattr(sim_run, "_run", spy)
    grad = jax.jit(jax.grad(loss), static_argnums=1)  # one program each (traced as eagerly)
    want = grad(k1, Auto())
    assert traced and all(traced)
    traced.clear()
    got = grad(k1, ForwardSensitivity(max_scalars=4))
    assert False in traced
    assert want != 0
    np.testing.assert_allclose(got, want, rtol=1e-10)


@pytest.mark.slow
def test_online_metrics_gradient_equals_the_reverse_pass():
    """``online_metrics`` (noise, a voltage limit): the gradient of a mix of its metrics
    w.r.t. (k1, theta) by forward sensitivities (``Auto``) equals the reverse pass's."""
    from piezojax.sim.run import online_metrics

    st = SimSettings(t_end=0.5, method="euler")
    sc = Scenario.create(Squdel.create(), PaperDisturbance.create(1.0))
    key = jax.random.PRNGKey(3)

    def loss(x, gradient):
        base = LoopParams.create(parameter_set(1))
        p = dataclasses.replace(
            base,
            controller=dataclasses.replace(base.controller, k1=x[0]),
            observer=dataclasses.replace(base.observer, theta=x[1]),
        )
        m = online_metrics(p, sc, st, 1e-3, key, u_limit=5.0, gradient=gradient)
        return m["ise"] + 1e-2 * m["ise_u_dot"] + m["soft_max_ratio"] + m["voltage_excess"]

    x0 = jnp.asarray([120.0, 8.8])
    got = jax.jit(jax.grad(loss), static_argnums=1)(x0, Auto())
    want = jax.jit(jax.grad(loss), static_argnums=1)(x0, REVERSE)
    assert np.all(np.asarray(want) != 0)
    np.testing.assert_allclose(got, want, rtol=1e-10)
