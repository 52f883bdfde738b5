"""Gradients through the full 10 s closed loop (paper mode, nominal scenario) against central
finite differences, checkpointed against plain reverse mode (STYLE.md, "Tests"), and every
gradient strategy (``piezojax.gradients``) against the others."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from rounding import DERIVATIVE_ULPS, derivative_atol, rounding_atol

from piezojax import (
    ControllerGains,
    LoopParams,
    ObserverGains,
    PaperDisturbance,
    Scenario,
    SimSettings,
    Squdel,
    parameter_set,
    simulate,
    trajectory_metrics,
)
from piezojax.gradients import Auto, ForwardSensitivity, Reverse
from piezojax.gradients.checkpoint import checkpoint_block

NAMES = ("k1", "k2", "theta", "A", "B", "Gamma")
K_O = float(ObserverGains.create().k_o)  # held fixed while theta moves
X0 = np.array([120.0, 100.0, 8.8, 0.40648, 0.40648, 0.00833])


def _ise(x, settings, gradient=Auto()):  # noqa: B008 (a frozen dataclass)
    """ISE = $\\int_0^{10} e^2 dt$ (trapezoid) as a function of (k1, k2, θ, A, B, Γ); A, B, Γ
    change in plant and model together (one parameter set feeds all three, as in Fig. 7)."""
    k1, k2, theta, A, B, G = (x[i] for i in range(6))
    P = dataclasses.replace(parameter_set(1), A=A, B=B, Gamma=G)
    params = LoopParams.create(
        P,
        observer=ObserverGains(theta=theta, l_o=jnp.asarray(10.2), k_o=jnp.asarray(K_O)),
        controller=ControllerGains.create(k1=k1, k2=k2),
    )
    sc = Scenario.create(Squdel.create(), PaperDisturbance.create(1.0))
    traj = simulate(params, sc, settings, gradient=gradient)
    return trajectory_metrics(traj, params.controller.l)["ise"]


#: the reverse pass (without it a gradient w.r.t. these six scalars at batch 1 takes forward
#: sensitivities)
REVERSE = Reverse()


@pytest.mark.slow
def test_grad_matches_central_differences_10s():
    st = SimSettings()  # the nominal 10 s, 1 ms, DOPRI5 paper loop
    x0 = jnp.asarray(X0)
    grad = np.asarray(jax.jit(jax.grad(lambda x: _ise(x, st)))(x0))
    # Central differences with a relative step h = 1e-6 |x_i|: the truncation error
    # h^2 |L'''|/6 is ~1e-12 relative; the roundoff error eps |L| / h ~ 1e-16 / 1e-6 = 1e-10
    # relative to L (the loss is a sum of 1e4 float64 terms: a few 1e-16 relative). A larger
    # step would also straddle more of the loss's kinks (the |v| and clip corners crossed by
    # the 10 000 steps move with the parameters), a smaller one would lose digits.
    h = 1e-6 * np.abs(X0)
    pts = np.concatenate([X0 + np.diag(h), X0 - np.diag(h)])
    vals = np.asarray(jax.jit(jax.vmap(lambda x: _ise(x, st)))(jnp.asarray(pts)))
    fd = (vals[:6] - vals[6:]) / (2 * h)
    L = float(_ise(x0, st))
    # FD noise floor ~ 1e2 eps |L| / h; the gradients span 3 orders of magnitude (|dL/dk1| ~
    # 1.6e-5, |dL/dB| ~ 2e-2), so compare each to its own size: measured agreement 1e-9 ... 7e-8
    # relative (the largest for Gamma, whose |h| kinks move with it); bound 1e-6.
    noise = 1e2 * np.finfo(float).eps * abs(L) / h
    for i, name in enumerate(NAMES):
        assert np.isfinite(grad[i]), name
        assert abs(grad[i] - fd[i]) <= 1e-6 * abs(fd[i]) + 10 * noise[i], (name, grad[i], fd[i])
    assert np.all(grad != 0.0)  # every parameter does reach the loss


@pytest.mark.slow
def test_checkpointed_and_plain_gradients_agree():
    """The reverse pass (each step rematerialised), stored residuals (``remat=False``),
    checkpointed blocks (``checkpoint=True``: 100 blocks of 100 steps) and the default
    (``Auto``: forward sensitivities for these six scalars) give one gradient. Euler steps: how
    the steps are stored or recomputed does not depend on the integrator, and one stage compiles
    several times faster than DOPRI5's six (whose strategies the next test compares)."""
    st = SimSettings(t_end=10.0, method="euler")
    x0 = jnp.asarray(X0)
    default = jax.jit(jax.grad(lambda x: _ise(x, st, REVERSE)))(x0)
    for g in (Reverse(remat=False), Reverse(checkpoint=True), Auto()):
        other = jax.jit(jax.grad(lambda x, g=g: _ise(x, st, g)))(x0)
        # the same operations, recomputed in the backward pass: equal to roundoff (measured
        # ~1e-15 relative); 1e-10 allows XLA to fuse the recomputation differently
        np.testing.assert_allclose(other, default, rtol=1e-10, atol=0, err_msg=str(g))


@pytest.mark.slow
def test_every_gradient_strategy_gives_the_same_gradient():
    """``Reverse``, ``ForwardSensitivity`` and ``Auto`` (forward sensitivities here) give one
    gradient of the ISE w.r.t. (k1, k2, θ) over 0.2 s: rounding only
    (``rounding.derivative_atol``). The rematerialised, stored and checkpointed reverse passes
    are compared over 10 s of Euler steps above, ``online_metrics`` and the sampled mode in
    test_sensitivity."""
    st = SimSettings(t_end=0.2)
    rest = jnp.asarray(X0[3:])
    grads = {g: jax.jit(jax.grad(lambda x, g=g: _ise(jnp.concatenate([x, rest]), st, g)))(
        jnp.asarray(X0[:3])) for g in (REVERSE, ForwardSensitivity(max_scalars=8), Auto())}  # fmt: skip
    want = grads[REVERSE]
    assert np.all(np.asarray(want) != 0)
    for g, got in grads.items():
        np.testing.assert_allclose(
            got, want, rtol=0, atol=derivative_atol(want, st), err_msg=str(g)
        )


@pytest.mark.slow  # seven compiled reverse-mode programs; the
# forward sensitivities' vmap and Hessian, and the barrier under every transformation, stay
# in the default suite (test_sensitivity, test_stacked_fusion_barrier_...)
def test_batched_and_second_order_derivatives():
    """``vmap`` of ``grad`` and of ``jacfwd`` equal a Python loop (through the batching rule of
    the stacked fusion barrier), and the Hessian through the rematerialised step equals the one
    through stored residuals (an earlier batching rule of that barrier broke it); the reverse
    pass's (``test_sensitivity`` checks the forward sensitivities')."""
    st = SimSettings(t_end=0.2)
    grad = jax.jit(jax.grad(lambda x: _ise(x, st, REVERSE)))
    for n in (1, 3):
        xs = jnp.asarray(X0) * jnp.linspace(0.98, 1.02, n)[:, None]
        loop = np.stack([grad(x) for x in xs])
        for how in (jax.grad, jax.jacfwd):
            batched = jax.jit(jax.vmap(how(lambda x: _ise(x, st, REVERSE))))(xs)
            np.testing.assert_allclose(batched, loop, rtol=0, atol=derivative_atol(loop, st),
                                       err_msg=f"{n} {how}")  # fmt: skip
    hess = jax.jit(jax.hessian(lambda x: _ise(x, st, REVERSE)))(jnp.asarray(X0))
    stored = jax.jit(jax.hessian(lambda x: _ise(x, st, Reverse(remat=False))))(jnp.asarray(X0))
    assert np.all(np.isfinite(hess))
    # second order: the tangent of a tangent, again ~3x the operations (rounding.py)
    tol = rounding_atol(stored, st, ulps=4 * DERIVATIVE_ULPS)
    np.testing.assert_allclose(hess, stored, rtol=0, atol=tol)


def _residuals_per_step(settings, gradient):
    """Numbers the reverse pass of the ISE stores (the leaves of ``jax.vjp``'s function), per
    scan step."""
    _, vjp_fn = jax.vjp(lambda x: _ise(x, settings, gradient), jnp.asarray(X0))
    return sum(leaf.size for leaf in jax.tree.leaves(vjp_fn)) / settings.n_steps


@pytest.mark.slow  # a memory claim, not a derivative
def test_remat_and_checkpoint_shrink_the_stored_residuals():
    """Measured at 2.5 s: about 292 numbers per step stored without ``remat``, 32 with it
    (the loop state, the hoisted signals, the loss's inputs), 4 with checkpointed blocks and
    signals evaluated in the step (``hoist=False``), which no longer grows with the state."""
    st = SimSettings(t_end=2.5)
    stored = _residuals_per_step(st, Reverse(remat=False))
    remat = _residuals_per_step(st, REVERSE)
    blocks = _residuals_per_step(st.replace(hoist=False), Reverse(checkpoint=True))
    assert remat < stored / 5, (stored, remat)
    assert blocks < remat / 4, (remat, blocks)


@pytest.mark.slow
def test_checkpoint_blocks_cover_every_step():
    """Block length ceil(sqrt(N)), and a remainder block when it does not divide N: the same
    trajectory as the plain scan for N = 1 (one block), a square (50 x 50: 2500 steps) and a
    prime (2003 steps). Euler steps: the blocks do not depend on the integrator."""
    assert [checkpoint_block(n) for n in (1, 2, 4, 5, 2500, 2003)] == [1, 2, 2, 3, 50, 45]
    params = LoopParams.create(parameter_set(1))
    sc = Scenario.create(Squdel.create(), PaperDisturbance.create(1.0))
    for t_end in (1e-3, 2.5, 2.003):
        st = SimSettings(t_end=t_end, method="euler", save=("f", "e"))
        a = simulate(params, sc, st).signals
        b = simulate(params, sc, st, gradient=Reverse(checkpoint=True)).signals
        for k in a:
            assert a[k].shape == (st.n_steps + 1,)
            # another program (a scan of blocks): rounding only (rounding.rounding_atol)
            np.testing.assert_allclose(a[k], b[k], rtol=0, atol=rounding_atol(a[k], st),
                                       err_msg=f"{t_end} {k}")  # fmt: skip


@pytest.mark.slow
def test_sampled_mode_gradient_finite_and_matches_fd():
    """A shorter sampled-mode run (the clean loop has no clips: kinks only at |v|, |h|)."""
    st = SimSettings(t_end=2.0, dt=1e-3, Ts=2e-3, mode="sampled")
    x0 = jnp.asarray(X0)
    grad = np.asarray(jax.jit(jax.grad(lambda x: _ise(x, st)))(x0))
    h = 1e-6 * np.abs(X0)
    pts = np.concatenate([X0 + np.diag(h), X0 - np.diag(h)])
    vals = np.asarray(jax.jit(jax.vmap(lambda x: _ise(x, st)))(jnp.asarray(pts)))
    fd = (vals[:6] - vals[6:]) / (2 * h)
    noise = 1e2 * np.finfo(float).eps * abs(float(_ise(x0, st))) / h
    assert np.all(np.isfinite(grad))
    # measured: 1e-9 ... 1e-8 relative, but 3e-6 for Gamma (h crosses 0 inside intervals, and
    # where it does moves with Gamma: FD straddles those kinks); bound 1e-5
    np.testing.assert_array_less(np.abs(grad - fd), 1e-5 * np.abs(fd) + 10 * noise)


def test_fusion_barriers_are_identities_in_value_jvp_and_vjp():
    """``_xla.barrier.materialize`` (performance only) must not change a value or a derivative
    in any of its placements, batched or not."""
    from piezojax._xla.barrier import materialize as _materialize

    pred = jnp.asarray(True)
    f = lambda x: jnp.tanh(x) * x  # noqa: E731
    x = jnp.linspace(-2.0, 2.0, 5)
    places = ((False, False), (False, True), (True, False), (True, True), ("differentiated", True))
    for primal, tangent in places:
        g = lambda y, p=primal, t=tangent: f(_materialize(pred, (y,), p, t)[0])  # noqa: E731
        np.testing.assert_array_equal(g(x), f(x))
        np.testing.assert_array_equal(jax.jvp(g, (x,), (x,))[1], jax.jvp(f, (x,), (x,))[1])
        total = lambda y, g=g: g(y).sum()  # noqa: E731
        np.testing.assert_array_equal(jax.grad(total)(x), jax.grad(lambda y: f(y).sum())(x))
        np.testing.assert_array_equal(jax.vmap(jax.grad(g))(x), jax.vmap(jax.grad(f))(x))
    with pytest.raises(ValueError, match="tangent too"):
        _materialize(pred, (x,), "differentiated", False)


@pytest.mark.slow
def test_stacked_fusion_barrier_is_an_identity_under_every_transformation():
    """Several values pass ``materialize`` stacked (a primitive with its own batching, JVP and
    transpose rules): values, JVP, VJP, the linear transpose, vmap over some of the values, a
    batched predicate and second derivatives all equal those of the plain function."""
    from piezojax._xla.barrier import materialize as _materialize

    pred = jnp.asarray(True)

    def f(a, b, c, barrier):
        if barrier is not None:
            a, b, c = _materialize(pred if barrier[2] is None else barrier[2], (a, b, c),
                                   barrier[0], barrier[1])  # fmt: skip
        return jnp.tanh(a) * b + c**3

    x = jnp.linspace(-2.0, 2.0, 5)
    args = (x, x**2 + 1.0, 0.5 * x)
    plain = lambda *a: f(*a, None)  # noqa: E731
    for how in ((True, False, None), (False, True, None), (True, True, None),
                ("differentiated", True, None)):  # fmt: skip
        g = lambda *a, h=how: f(*a, h)  # noqa: E731
        np.testing.assert_array_equal(g(*args), plain(*args))
        for i in range(3):
            dg, df = (jax.grad(lambda *a, fn=fn, i=i: fn(*a)[i], argnums=(0, 1, 2))(*args)
                      for fn in (g, plain))  # fmt: skip
            np.testing.assert_allclose(dg, df, rtol=1e-15, atol=0)
        for i in range(3):  # one argument differentiated, the others constant
            d1, d0 = (jax.grad(lambda a, fn=fn, i=i: fn(*args[:i], a, *args[i + 1 :]).sum())(args[i])
                      for fn in (g, plain))  # fmt: skip
            np.testing.assert_allclose(d1, d0, rtol=1e-15, atol=0)
        t = (x, -x, 2 * x)
        np.testing.assert_allclose(jax.jvp(g, args, t)[1], jax.jvp(plain, args, t)[1], rtol=1e-15)
        for axes in ((0, None, 0), (None, 0, None), (0, 0, 0)):
            vg = jax.vmap(jax.grad(lambda a, b, c, fn=g: fn(a, b, c).sum(), argnums=(0, 1, 2)),
                          in_axes=axes)  # fmt: skip
            vp = jax.vmap(jax.grad(lambda a, b, c: plain(a, b, c).sum(), argnums=(0, 1, 2)),
                          in_axes=axes)  # fmt: skip
            a3 = tuple(a if ax == 0 else a[0] for a, ax in zip(args, axes, strict=True))
            np.testing.assert_allclose(vg(*a3), vp(*a3), rtol=1e-15, atol=0)
        hess = jax.hessian(lambda a, fn=g: fn(a, args[1], args[2]).sum())(x)
        np.testing.assert_allclose(hess, jax.hessian(lambda a: plain(a, *args[1:]).sum())(x),
                                   rtol=1e-15, atol=0)  # fmt: skip
    lin = jax.linear_transpose(lambda a, b, c: _materialize(pred, (a, b, c)), *args)
    ct = (x + 3.0, -x, x**3)
    for got, want in zip(lin(ct), ct, strict=True):
        np.testing.assert_array_equal(got, want)
    # a batched and an unbatched value through the tangent barrier in a checkpointed scan under
    # vmap (the loop's case): the unbatched one's tangent must stay unbatched, as its primal is
    K = jnp.arange(3.0)

    def h(a, k, barrier):
        def body(c, _):
            c2, k2 = _materialize(pred, (c, k), barrier, True) if barrier is not None else (c, k)
            return jnp.sin(c2) * k2[1] + k2[2], None

        return jax.lax.scan(jax.checkpoint(body), a, None, length=3)[0]

    dK = [jax.grad(lambda k, b=b: jax.vmap(lambda a: h(a, k, b))(x + 0.3).sum())(K)
          for b in (None, False, "differentiated")]  # fmt: skip
    assert np.all(dK[0][1:] != 0)
    for d in dK[1:]:
        np.testing.assert_allclose(d, dK[0], rtol=1e-15, atol=0)
    preds = jnp.array([True, True, True, True, True])
    batched = jax.vmap(lambda p, a, b, c: f(a, b, c, (True, True, p)))(preds, *args)
    np.testing.assert_array_equal(batched, plain(*args))
