"""The digital controller (``sim.digital.controller_step``) and the sampled loop with the held
measurement (SPEC §5, "What firmware sees"): against an independent NumPy loop written from
SPEC §5's words, converging to the continuous sampled mode as Ts -> 0 at first order, under
jit/vmap and in float32, its jaxpr made of the primitives a C emitter supports, and the bad
input it refuses. Euler where the integrator does not matter (one stage compiles faster)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference_loop import _bouc_wen, _coefficients, _sat, _squdel
from rounding import rounding_atol

from piezojax import (
    ControllerGains,
    LoopParams,
    PaperDisturbance,
    PIPlantParams,
    Scenario,
    SimSettings,
    Squdel,
    parameter_set,
    simulate,
)
from piezojax.config.simulation import parse_config
from piezojax.models.params import force_coefficients
from piezojax.sim.digital import (
    STATE_FIELDS,
    ControllerParams,
    ControllerState,
    controller_init,
    controller_params,
    controller_step,
)

STATES = ("f", "h", "u", "f_hat", "h_hat", "delta_hat", "int_e")
KINDS = ("blf", "pi_ff", "smc_ff")
#: The classical RK4 tableau, written here apart from ``sim.integrate``: (c, a rows, b).
RK4 = ((0.0, 0.5, 0.5, 1.0), ((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)),
       (1 / 6, 1 / 3, 1 / 3, 1 / 6))  # fmt: skip
EULER = ((0.0,), ((),), (1.0,))
#: The primitives the C emitter is asked to support (issue 21 §3), with ``jit`` (pjit's name)
#: and ``slice`` (the observer gain K is a (3,) array; its three entries are sliced once).
EMITTER_PRIMITIVES = set(
    "add sub mul div neg max min abs sign exp log tanh sqrt pow integer_pow select_n lt le gt ge "
    "eq ne and or not convert_element_type pjit jit scan custom_jvp_call broadcast_in_dim "
    "squeeze reshape concatenate slice".split()
)


def _scenario(dtype=None):
    return Scenario.create(Squdel.create(dtype=dtype), PaperDisturbance.create(dtype=dtype),
                           f0=1.5, h0=2.0, dtype=dtype)  # fmt: skip


def _params(kind, plant=None):
    P = parameter_set(1)
    p = LoopParams.create(P, controller=ControllerGains.create(kind))
    return p if plant is None else LoopParams(plant, p.model, p.observer, p.controller)


def _rk(rate, x, dt, tab, t0=0.0):
    """One explicit RK step of x' = rate(t, x) (lists of floats)."""
    c, a, b = tab
    ks = []
    for i in range(len(b)):
        xi = [xj + dt * sum(aij * k[j] for aij, k in zip(a[i], ks, strict=False))
              for j, xj in enumerate(x)]  # fmt: skip
        ks.append(rate(t0 + c[i] * dt, xi))
    return [xj + dt * sum(bi * k[j] for bi, k in zip(b, ks, strict=True))
            for j, xj in enumerate(x)]  # fmt: skip


def held_reference(params, Ts, dt, n, tab, noise, delay=0, plant_rate=None, x0=()):
    """The held loop from SPEC §5's words, in plain Python: at t_k the controller reads
    y_k = f(t_k - d Ts) + noise_k, f^d(t_k), f^d'(t_k); evaluates the observer's h_hat' with
    v_{k-1}, computes v_k, and integrates its observer, its integral of y_k - f^d(t_k) and its
    voltage (rate v_k) over the period with every input held; the plant (f, h, internal x) is
    integrated with v_k held and the disturbance G (2 cos t + 1) at the stage times. Returns
    the seven states at every sample and the v_k."""
    cp = _coefficients(params.plant) if plant_rate is None else plant_rate[0]
    cm = _coefficients(params.model)
    gn = ("l", "k1", "k2", "L1", "M1", "L2", "M2", "k_p", "k_i", "beta", "alpha")
    g = {k: float(getattr(params.controller, k)) for k in gn}
    kind = params.controller.kind
    th, lo, ko = (float(getattr(params.observer, k)) for k in ("theta", "l_o", "k_o"))
    K1, K2, K3 = 3 * th, 3 * th**2 / lo, (th**3 + 2 * ko * lo) / lo  # SPEC §2, closed form
    plant = [1.5, 2.0, *x0]  # f, h, x
    ctl = [0.0, 0.0, 0.0, 0.0, 0.0]  # u, f_hat, h_hat, delta_hat, int_e
    v_prev, m = 0.0, int(round(Ts / dt))
    fs, rows, vs = [1.5], [], []
    for k in range(n + 1):
        tk = k * Ts
        u, fh, hh, dh, ie = ctl
        rows.append([plant[0], plant[1], *ctl])
        y = fs[max(k - delay, 0)] + noise[k]
        fd, fd_rate = _squdel(tk)
        e, eps = y - fd, fh - y
        hh_rate = _bouc_wen(cm, hh, v_prev) - K2 * eps
        ff = cm["a1"] * y - cm["a3"] * u + cm["a4"] * hh_rate + cm["a5"] * hh + fd_rate
        if kind == "blf":
            gap = g["l"] ** 2 - e * e
            s1 = _sat(-gap * g["k1"] * e, g["L1"], g["M1"])
            s2 = _sat(-g["k2"] * e / gap, g["L2"], g["M2"])
            v = (s1 + s2 + ff - dh) / cm["a2"]
        elif kind == "pi_ff":
            v = (-g["k_p"] * e - g["k_i"] * ie + ff) / cm["a2"]
        else:
            s = e + g["alpha"] * ie
            v = (-g["beta"] * (s > 0) + g["beta"] * (s < 0) + ff) / cm["a2"]
        vs.append(v)
        if k == n:
            break

        def ctl_rate(t, x, v=v, y=y, fd=fd):
            u, fh, hh, dh, ie = x
            eps = fh - y
            hh_dot = _bouc_wen(cm, hh, v) - K2 * eps
            fh_dot = (-cm["a1"] * fh + cm["a2"] * v + cm["a3"] * u - cm["a4"] * hh_dot
                      - cm["a5"] * hh + dh - K1 * eps)  # fmt: skip
            return [v, fh_dot, hh_dot, -K3 * eps, y - fd]

        def plant_rate_(t, x, v=v):
            f, h, u = x[:3]
            if plant_rate is None:
                h_dot, x_dot = _bouc_wen(cp, h, v), []
            else:
                h_dot, x_dot = plant_rate[1](x[3:], u, v)
            f_dot = (-cp["a1"] * f + cp["a2"] * v + cp["a3"] * u - cp["a4"] * h_dot
                     - cp["a5"] * h + 2 * math.cos(t) + 1)  # fmt: skip
            return [f_dot, h_dot, v, *x_dot]

        xp = [plant[0], plant[1], u, *plant[2:]]
        for j in range(m):
            ctl = _rk(ctl_rate, ctl, dt, tab)
            xp = _rk(plant_rate_, xp, dt, tab, tk + j * dt)
        plant = [xp[0], xp[1], *xp[3:]]
        fs.append(plant[0])
        v_prev = v
    return np.array(rows), np.array(vs)


def _assert_matches(traj, rows, vs, steps, stages):
    """The loop's states and v against the reference: the same operations in another order,
    so rounding only (``rounding.rounding_atol``: 4 ulps per stage and step, accumulated
    linearly)."""
    for i, k in enumerate(STATES):
        np.testing.assert_allclose(np.asarray(traj[k]), rows[:, i], rtol=0, err_msg=k,
                                   atol=rounding_atol(rows[:, i], steps=steps, stages=stages))  # fmt: skip
    np.testing.assert_allclose(np.asarray(traj["u_dot"]), vs, rtol=0, err_msg="v",
                               atol=rounding_atol(vs, steps=steps, stages=stages))  # fmt: skip


@pytest.mark.parametrize("kind", KINDS)
def test_held_loop_matches_an_independent_numpy_loop(kind):
    """0.5 s at Ts = 1 ms, 4 RK4 substeps, with measurement noise, for each law."""
    st = SimSettings(t_end=0.5, dt=2.5e-4, Ts=1e-3, mode="sampled", method="rk4",
                     measurement="held")  # fmt: skip
    noise = 0.01 * np.random.default_rng(0).standard_normal(st.n_steps + 1)
    params = _params(kind)
    traj = simulate(params, _scenario(), st, jnp.asarray(noise))
    rows, vs = held_reference(params, st.Ts, st.dt, st.n_steps, RK4, noise)
    _assert_matches(traj, rows, vs, st.n_steps * st.substeps, 4)


def test_held_loop_with_a_pi_plant_and_a_delay_matches_the_numpy_loop():
    """A plant with internal states (Prandtl–Ishlinskii plays, carried after the seven) and a
    sensor delay of two samples, Euler substeps."""
    P = parameter_set(1)
    r, w, eps = np.array([0.5, 1.5]), np.array([0.2, 0.1]), 0.5
    pi = PIPlantParams.create(alpha1=P.alpha1, alpha2=P.alpha2, p=P.p, c_ob=P.c_ob, k_ob=P.k_ob,
                              w0=0.8, weights=w, thresholds=r, eps=eps)  # fmt: skip
    d_p = 0.8 + w.sum()

    def rate(z, u, v):  # an independent NumPy smoothed play operator
        sig = lambda x: 1.0 / (1.0 + math.exp(-x))  # noqa: E731
        dz = [max(v, 0.0) * sig((u - zi - ri) / eps) + min(v, 0.0) * sig((zi - u - ri) / eps)
              for zi, ri in zip(z, r, strict=True)]  # fmt: skip
        return d_p * v - (0.8 * v + float(np.dot(w, dz))), dz

    c = force_coefficients(pi)
    coefs = {k: float(getattr(c, k)) for k in ("a1", "a2", "a3", "a4", "a5")}
    st = SimSettings(t_end=0.3, dt=2.5e-4, Ts=1e-3, mode="sampled", method="euler",
                     measurement="held", max_delay=2)  # fmt: skip
    params = _params("blf", plant=pi)
    noise = np.zeros(st.n_steps + 1)
    traj = simulate(params, _scenario(), st, delay=2)
    rows, vs = held_reference(params, st.Ts, st.dt, st.n_steps, EULER, noise, delay=2,
                              plant_rate=(coefs, rate), x0=(0.0, 0.0))  # fmt: skip
    _assert_matches(traj, rows, vs, st.n_steps * st.substeps, 1)


def test_held_with_one_euler_substep_is_the_continuous_sampled_loop():
    """With Ts = dt and Euler, the continuous sampled loop also reads every input at t_k only:
    the two are the same equations, equal to rounding."""
    kw = dict(t_end=0.3, dt=1e-3, mode="sampled", method="euler")
    params = _params("blf")
    noise = jnp.asarray(0.01 * np.random.default_rng(1).standard_normal(301))
    a = simulate(params, _scenario(), SimSettings(**kw), noise)
    b = simulate(params, _scenario(), SimSettings(**kw, measurement="held"), noise)
    for k in (*STATES, "u_dot", "h_hat_dot", "sigma1", "sigma2"):
        np.testing.assert_allclose(np.asarray(b[k]), np.asarray(a[k]), rtol=0, err_msg=k,
                                   atol=rounding_atol(np.asarray(a[k]), steps=300, stages=1))  # fmt: skip


def _held_minus_continuous(kind, Ts, t_end=0.48, coarse=1.6e-3):
    """max |f_held - f_continuous| on the samples common to every Ts (multiples of
    ``coarse``), at 4 Euler substeps per period."""
    kw = dict(t_end=t_end, dt=Ts / 4, Ts=Ts, mode="sampled", method="euler")
    params = _params(kind)
    a = simulate(params, _scenario(), SimSettings(**kw))
    b = simulate(params, _scenario(), SimSettings(**kw, measurement="held"))
    stride = int(round(coarse / Ts))
    return float(np.max(np.abs(np.asarray(a["f"]) - np.asarray(b["f"]))[::stride]))


def test_held_converges_to_continuous_at_first_order():
    """Holding y_k over the period moves the observer by O(Ts): halving Ts halves the
    difference from the continuous sampled loop (PI+FF, whose law is linear in e; measured
    ratio 1.93, first order within [1.6, 2.5])."""
    d1, d2 = (_held_minus_continuous("pi_ff", Ts) for Ts in (8e-4, 4e-4))
    assert 0 < d2 < d1 < 0.05
    assert 1.6 < d1 / d2 < 2.5, (d1, d2)


@pytest.mark.slow
def test_held_converges_to_continuous_for_the_barrier_law():
    """The barrier law: the ratio of the differences at halved Ts tends to 2 (its saturations
    make the large-Ts end superlinear: measured 2.96, 2.43, 2.25)."""
    d = [_held_minus_continuous("blf", Ts) for Ts in (1.6e-3, 8e-4, 4e-4, 2e-4)]
    ratios = np.array(d[:-1]) / np.array(d[1:])
    assert np.all(np.diff(d) < 0) and np.all(ratios > 1.6), d
    assert 1.6 < ratios[-1] < 2.5, ratios


def test_loop_controller_is_controller_step_iterated_and_u_integrates_v():
    """The loop's controller is ``controller_step`` iterated on its own state: replaying the
    loop's measurements y_k = f(t_k) + noise_k gives its v_k and states (another compiled
    arrangement: rounding). The voltage the plant sees equals the controller's u at every
    sample: u_{k+1} = u_k + Ts v_k (the held rate's exact integral; to rounding)."""
    st = SimSettings(t_end=0.1, dt=2.5e-4, Ts=1e-3, mode="sampled", method="rk4",
                     measurement="held")  # fmt: skip
    params, sc = _params("blf"), _scenario()
    noise = 0.01 * np.random.default_rng(2).standard_normal(st.n_steps + 1)
    traj = simulate(params, sc, st, jnp.asarray(noise))
    cp, cs = controller_params(params, st), controller_init(params, sc, st)
    step = jax.jit(controller_step)
    t = np.asarray(traj["t"])
    f_ref, f_ref_rate = sc.reference.value(t), sc.reference.rate(t)
    y = np.asarray(traj["f"]) + noise
    rows, vs = [], []
    for k in range(st.n_steps + 1):
        rows.append([getattr(cs, n) for n in ("u", "f_hat", "h_hat", "delta_hat", "int_e")])
        cs, v = step(cp, cs, y[k], f_ref[k], f_ref_rate[k])
        vs.append(v)
    rows, vs = np.array(rows), np.array(vs)
    steps = st.n_steps * st.substeps
    for i, k in enumerate(STATES[2:]):
        np.testing.assert_allclose(np.asarray(traj[k]), rows[:, i], rtol=0, err_msg=k,
                                   atol=rounding_atol(rows[:, i], steps=steps, stages=4))  # fmt: skip
    np.testing.assert_allclose(np.asarray(traj["u_dot"]), vs, rtol=0,
                               atol=rounding_atol(vs, steps=steps, stages=4))  # fmt: skip
    u, v = np.asarray(traj["u"]), np.asarray(traj["u_dot"])
    np.testing.assert_allclose(u[1:], u[:-1] + st.Ts * v[:-1], rtol=0,
                               atol=rounding_atol(u, steps=st.substeps, stages=4))  # fmt: skip


@pytest.mark.slow
def test_gradient_through_the_held_loop_matches_finite_differences():
    """Tuning runs in the held mode: d ISE / d(k1, theta) by reverse mode against central
    differences (step 1e-4 relative: truncation ~1e-8 relative, rounding ~1e-12/1e-4)."""
    import dataclasses

    from piezojax import trajectory_metrics

    st = SimSettings(t_end=0.3, dt=2.5e-4, Ts=1e-3, mode="sampled", method="euler",
                     measurement="held")  # fmt: skip
    params, sc = _params("blf"), _scenario()

    def ise(k1, theta):
        p = dataclasses.replace(
            params,
            controller=dataclasses.replace(params.controller, k1=k1),
            observer=dataclasses.replace(params.observer, theta=theta),
        )
        return trajectory_metrics(simulate(p, sc, st), p.controller.l)["ise"]

    g = jax.jit(jax.grad(ise, argnums=(0, 1)))(120.0, 8.8)
    for i, (x, h) in enumerate(((120.0, 1.2e-2), (8.8, 8.8e-4))):
        args = [120.0, 8.8]
        args[i] = x + h
        up = float(ise(*args))
        args[i] = x - h
        fd = (up - float(ise(*args))) / (2 * h)
        np.testing.assert_allclose(float(g[i]), fd, rtol=1e-5)


def _states(cs: ControllerState) -> np.ndarray:
    return np.stack([np.asarray(getattr(cs, n)) for n in STATE_FIELDS], axis=-1)


def test_controller_step_under_jit_and_vmap_equals_a_python_loop(kind="blf"):
    """A batch of 4 states and measurements, 3 periods: vmap(jit) against one call at a
    time (the same operations batched: rounding)."""
    st = SimSettings(t_end=1.0, dt=2.5e-4, Ts=1e-3, mode="sampled", method="dopri5",
                     measurement="held")  # fmt: skip
    params, sc = _params(kind), _scenario()
    cp, cs0 = controller_params(params, st), controller_init(params, sc, st)
    rng = np.random.default_rng(3)
    batch = ControllerState(*(jnp.asarray(getattr(cs0, n) + 0.1 * rng.standard_normal(4))
                              for n in STATE_FIELDS))  # fmt: skip
    ys = 1.5 + 0.1 * rng.standard_normal((3, 4))
    vstep = jax.jit(jax.vmap(controller_step, in_axes=(None, 0, 0, None, None)))
    one = jax.jit(controller_step)
    got, want = batch, [jax.tree.map(lambda a, b=b: a[b], batch) for b in range(4)]
    for k in range(3):
        got, v = vstep(cp, got, jnp.asarray(ys[k]), 2.0, -0.1)
        for b in range(4):
            want[b], vb = one(cp, want[b], ys[k, b], 2.0, -0.1)
            np.testing.assert_allclose(float(v[b]), float(vb), rtol=0,
                                       atol=rounding_atol(vb, steps=4 * (k + 1), stages=6))  # fmt: skip
    w = np.stack([_states(s) for s in want])
    np.testing.assert_allclose(_states(got), w, rtol=0,
                               atol=rounding_atol(w, steps=12, stages=6))  # fmt: skip


def test_controller_step_runs_in_float32():
    """Every leaf float32 in, float32 out; 50 periods agree with float64 to float32 rounding
    (``rounding_atol`` in float32's eps over the substeps, and a factor 10 for the inputs and
    gains rounded to float32 once)."""
    st = SimSettings(t_end=1.0, dt=2.5e-4, Ts=1e-3, mode="sampled", method="rk4",
                     measurement="held")  # fmt: skip
    params, sc = _params("blf"), _scenario()
    step = jax.jit(controller_step)
    out = {}
    for dtype in (jnp.float32, jnp.float64):
        cp = controller_params(params, st, dtype=dtype)
        cs = controller_init(params, sc, st, dtype=dtype)
        vs = []
        for k in range(50):
            y = jnp.asarray(1.5 + 0.01 * k, dtype)
            cs, v = step(cp, cs, y, jnp.asarray(2.0, dtype), jnp.asarray(0.0, dtype))
            vs.append(v)
        assert all(leaf.dtype == dtype for leaf in jax.tree.leaves(cs)) and v.dtype == dtype
        out[dtype] = (np.array(vs, dtype=np.float64), _states(cs).astype(np.float64))
    v32, s32 = out[jnp.float32]
    v64, s64 = out[jnp.float64]
    ref = v64.astype(np.float32)
    np.testing.assert_allclose(v32, v64, rtol=0, atol=10 * rounding_atol(ref, steps=200, stages=4))
    np.testing.assert_allclose(s32, s64, rtol=0,
                               atol=10 * rounding_atol(s64.astype(np.float32), steps=200, stages=4))  # fmt: skip


def _primitives(jaxpr, found):
    for eqn in jaxpr.eqns:
        found.add(eqn.primitive.name)
        for p in eqn.params.values():
            for sub in p if isinstance(p, (list, tuple)) else (p,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    _primitives(inner, found)
    return found


@pytest.mark.parametrize("method", ["dopri5", "euler"])
@pytest.mark.parametrize("kind", KINDS)
def test_controller_step_jaxpr_has_only_emitter_primitives(kind, method):
    """What ``piezojax export`` walks: plain primitives, ``jit`` and one ``scan`` over the
    substeps; no barrier, no cond, no while."""
    st = SimSettings(t_end=1.0, dt=2.5e-4, Ts=1e-3, mode="sampled", method=method,
                     measurement="held")  # fmt: skip
    params = _params(kind)
    cp, cs = controller_params(params, st), controller_init(params, _scenario(), st)
    jaxpr = jax.make_jaxpr(controller_step)(cp, cs, 1.5, 2.0, 0.0).jaxpr
    found = _primitives(jaxpr, set())
    assert found <= EMITTER_PRIMITIVES, found - EMITTER_PRIMITIVES
    assert [e.primitive.name for e in jaxpr.eqns].count("scan") == 1
    assert all(v.aval.shape == () for v in jaxpr.outvars)  # scalars out


def test_controller_params_fields():
    """The API the C exporter reads: field order, static fields, K of shape (3,)."""
    st = SimSettings(t_end=1.0, dt=2.5e-4, Ts=1e-3, mode="sampled", method="rk4")
    cp = controller_params(_params("pi_ff"), st)
    assert isinstance(cp, ControllerParams)
    assert (cp.dt, cp.substeps, cp.method, cp.Ts) == (2.5e-4, 4, "rk4", 1e-3)
    assert cp.K.shape == (3,) and cp.gains.kind == "pi_ff"
    assert len(jax.tree.leaves(cp)) == 8 + 1 + 12  # model, K, gains: dt, substeps, method static
    assert STATE_FIELDS == ("u", "f_hat", "h_hat", "delta_hat", "int_e", "v")


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="measurement = 'held' needs mode = 'sampled'"):
        SimSettings(t_end=1.0, mode="paper", measurement="held")
    with pytest.raises(ValueError, match=r"measurement must be one of \('continuous', 'held'\)"):
        SimSettings(t_end=1.0, mode="sampled", measurement="sampled")
    held = SimSettings(t_end=0.01, mode="sampled", method="euler", measurement="held")
    full = _params("blf_full_state")
    with pytest.raises(ValueError, match="blf_full_state reads the true plant"):
        simulate(full, _scenario(), held)
    with pytest.raises(ValueError, match="blf_full_state reads the true plant"):
        controller_params(full, held)
    with pytest.raises(ValueError, match="needs mode = 'sampled'"):
        controller_params(_params("blf"), SimSettings(t_end=1.0))


_CONFIG = """
[plant]
set = 1
[controller]
kind = "pi_ff"
[reference]
kind = "squdel"
omega = 1.0
kappa = 0.09
[disturbance]
kind = "paper"
gain = 1.0
[simulation]
t_end = 0.05
dt = 2.5e-4
Ts = 1e-3
mode = "sampled"
method = "euler"
measurement = "held"
"""


def test_a_held_config_parses_and_runs():
    import tomllib

    from piezojax.config.common import ConfigError

    cfg = parse_config(tomllib.loads(_CONFIG))
    assert cfg.settings.measurement == "held" and cfg.settings.substeps == 4
    traj = simulate(cfg.params, cfg.scenario, cfg.settings)
    assert traj["f"].shape == (51,) and bool(jnp.all(jnp.isfinite(traj["u"])))
    assert parse_config(tomllib.loads(_CONFIG.replace('measurement = "held"\n', ""))
                        ).settings.measurement == "continuous"  # fmt: skip
    with pytest.raises(ConfigError, match="needs mode = 'sampled'"):
        parse_config(tomllib.loads(_CONFIG.replace('mode = "sampled"', 'mode = "paper"')
                                   .replace("Ts = 1e-3\n", "")))  # fmt: skip
