"""The closed loop against an independent solver, its convergence in dt, batching, compilation
caching, and what happens past the barrier (SPEC §3-§5).

The reference for the ``sampled`` mode is the independent plain-Python/SciPy loop of
``tests/reference_loop.py``, written from SPEC §5.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference_loop import SINES, _paper_disturbance, _sines, sampled_reference
from rounding import rounding_atol

from piezojax import (
    ControllerGains,
    LoopParams,
    ObserverGains,
    PaperDisturbance,
    Scenario,
    SimSettings,
    SimulationDiverged,
    Squdel,
    SumOfSines,
    observer_gain,
    parameter_set,
    simulate,
    trajectory_metrics,
)
from piezojax.models.signals import Constant

STATES = ("f", "h", "u", "f_hat", "h_hat", "delta_hat", "int_e")


def _states(traj):
    return np.stack([np.asarray(traj[n]) for n in STATES], axis=1)


def _without_gamma(P):
    """Set 1 with Gamma = 0: then, with v held, the only non-smooth term of the vector field
    ($\\Gamma v |h|$, kinked where h or $\\hat h$ crosses 0) is gone, and the ODE is analytic
    within each sample interval."""
    return dataclasses.replace(P, Gamma=jnp.zeros_like(P.Gamma))


def _smooth_scenario():
    return Scenario.create(Squdel.create(), SumOfSines.create(**SINES))


Z0 = [1.5, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # SPEC §4's initial state


# --- 1. agreement with solve_ivp --------------------------------------------------------------


def test_sampled_mode_matches_solve_ivp_when_smooth():
    """Ts = 10 ms, DOPRI5 substeps of 1 ms, 2 s (before the squdel's fast front at 3π/2, where
    the nominal gains make the 10 ms loop very sensitive, see the nominal test below)."""
    params = LoopParams.create(_without_gamma(parameter_set(1)))
    st = SimSettings(t_end=2.0, dt=1e-3, Ts=1e-2, mode="sampled")
    traj = simulate(params, _smooth_scenario(), st)
    half = simulate(params, _smooth_scenario(), st.replace(dt=5e-4))
    ref, v_ref = sampled_reference(params, lambda t, _: _sines(t), Z0, st.Ts, st.n_steps)
    z, z_half = _states(traj), _states(half)
    # DOPRI5 is 5th order: the error of the 1 ms run is |z(dt) - z(dt/2)| * 32/31 (Richardson);
    # 4x that covers a pre-asymptotic constant. scipy's own error: rtol = atol = 1e-12 per
    # interval over 200 intervals, at most ~2e-10 of the state's scale.
    scale = np.maximum(1.0, np.abs(ref).max(axis=0))
    tol = 4 * np.abs(z - z_half).max(axis=0) + 2e-10 * scale
    err = np.abs(z - ref).max(axis=0)
    assert np.all(err <= tol), dict(zip(STATES, zip(err, tol, strict=True), strict=True))
    assert err.max() < 1e-9  # i.e. the two implementations agree to ~1e-10 (measured 8e-11)
    # v is a function of the state at the sample, with slope ~ k2/(l^2 a2) ~ 290 (V/s)/mN
    np.testing.assert_allclose(np.asarray(traj["u_dot"])[:-1], v_ref, atol=300 * tol.max())


def test_sampled_mode_matches_solve_ivp_with_hysteresis_kinks():
    """The same with set 1's Gamma: h and h-hat cross 0 inside intervals (Gamma v |h| kinks),
    where fixed-step DOPRI5 is only locally O(dt^2 * 2 Gamma |v h'|) ~ 1e-7 per crossing."""
    params = LoopParams.create(parameter_set(1))
    st = SimSettings(t_end=2.0, dt=1e-3, Ts=1e-2, mode="sampled")
    traj = simulate(params, _smooth_scenario(), st)
    ref, _ = sampled_reference(params, lambda t, _: _sines(t), Z0, st.Ts, st.n_steps)
    crossings = np.sum(np.diff(np.sign(ref[:, [1, 4]]), axis=0) != 0)
    assert crossings >= 2  # the kinks this test is about do occur
    err = np.abs(_states(traj) - ref).max(axis=0)
    # measured 1e-6 ... 5e-6 (about 10 kinks' local errors, propagated by the stable loop)
    assert err.max() < 2e-5, dict(zip(STATES, err, strict=True))


@pytest.mark.slow
def test_sampled_mode_nominal_paper_scenario_matches_solve_ivp():
    """The nominal scenario (PaperDisturbance with its jumps, set 1) in sampled mode, Ts = 5 ms
    (the BLF's linearised rate near e = 0 is k2/l^2 + k1 l^2 ~ 290 1/s, so Ts < 2/290 s keeps the
    sampled loop stable; at Ts = 10 ms it is chaotic-sensitive near the front at t = 3π/2).

    The disturbance jumps at 5.5, 6.5, 7.5 s fall on the grid. The fixed-step loop evaluates
    δ at the stage times, so the last stage (c = 1, weight b6 = 11/84) of the substep ending at
    a jump already sees the new level: a first-order error b6 · dt · |Δδ| = 5.2e-4 mN for the
    Δδ = −4 jump at 6.5 s (the reference integrates the continuous ODE). So: the error is
    bounded by that, and halves with dt.
    """
    params = LoopParams.create(parameter_set(1))
    sc = Scenario.create(Squdel.create(), PaperDisturbance.create(1.0))
    st = SimSettings(t_end=10.0, dt=1e-3, Ts=5e-3, mode="sampled")
    traj = simulate(params, sc, st)
    half = simulate(params, sc, st.replace(dt=5e-4))
    ref, _ = sampled_reference(params, _paper_disturbance, Z0, st.Ts, st.n_steps)
    jump = 11 / 84 * st.dt * 4.0
    err = np.abs(_states(traj) - ref)
    err_half = np.abs(_states(half) - ref)
    before = int(round(5.5 / st.Ts))
    # before the first jump only the Gamma kinks act (see the test above)
    assert err[:before].max() < 2e-5  # (the sample at 5.5 s already carries the jump error)
    # after it, within 3 jump errors (measured 1.0 ... 2.0 for f, h, u, f-hat, h-hat). The
    # observer turns an f error into a delta-hat error through K3/K1 = 7.6 (measured 8.0 jumps).
    tol = np.full(7, 3 * jump)
    tol[STATES.index("delta_hat")] *= float(observer_gain(params.observer)[2]
                                             / observer_gain(params.observer)[0])  # fmt: skip
    assert np.all(err.max(axis=0) < tol), err.max(axis=0) / jump
    # first order in dt: halving dt halves the jump error (the kinks' O(dt^2) part is 100x less)
    ratio = err[before:, 0].max() / err_half[before:, 0].max()
    assert 1.8 < ratio < 2.2, ratio


# --- 2. convergence order in dt ---------------------------------------------------------------


@pytest.mark.parametrize(
    "method, order", [("rk4", 4), pytest.param("dopri5", 5, marks=pytest.mark.slow)]
)
def test_sampled_mode_convergence_order(method, order):
    """Ts fixed at 10 ms, substep dt = Ts/1, /2, /4, /8; v is held and Gamma = 0, so the ODE is
    analytic between samples and the global error is C dt^p. Successive differences
    d_i = |z(dt_i) - z(dt_i/2)| then shrink by 2^p: p_obs = log2(d_i / d_{i+1})."""
    params = LoopParams.create(_without_gamma(parameter_set(1)))
    sc = _smooth_scenario()
    base = SimSettings(t_end=2.0, Ts=1e-2, dt=1e-2, mode="sampled", method=method)
    runs = [_states(simulate(params, sc, base.replace(dt=1e-2 / 2**i))) for i in range(4)]
    d = [np.abs(a - b).max() for a, b in zip(runs[:-1], runs[1:], strict=True)]
    # roundoff floor: ~1e-14 * scale (17) * 1600 substeps ~ 3e-10 << smallest difference
    assert d[-1] > 1e-8 if order == 4 else d[-1] > 1e-10, d
    p_obs = np.log2(np.array(d[:-1]) / np.array(d[1:]))
    # h = 10 ms is already asymptotic (|lambda h| ~ 0.2 for the observer's fastest pole): allow
    # +-0.4 around the nominal order for the next-order term
    assert np.all(np.abs(p_obs - order) < 0.4), p_obs


@pytest.mark.slow
def test_paper_mode_is_first_order_in_dt():
    """The published loop uses one-step memories of h', so it is a sampled-data system whose
    period is dt: its result moves O(dt) as dt halves (SPEC §5), and little in absolute terms."""
    params = LoopParams.create(parameter_set(1))
    sc = Scenario.create(Squdel.create(), PaperDisturbance.create(1.0))
    runs = []
    for i in range(3):
        st = SimSettings(t_end=3.0, dt=1e-3 / 2**i)
        runs.append(_states(simulate(params, sc, st))[:: 2**i])  # on the 1 ms grid
    late = int(0.5 / 1e-3)
    d_all = [np.abs(a - b).max(axis=0) for a, b in zip(runs[:-1], runs[1:], strict=True)]
    d_late = [np.abs(a - b)[late:].max(axis=0) for a, b in zip(runs[:-1], runs[1:], strict=True)]
    # Start-up: the memories start at 0 while the true h' is large, and the ±100 clips act, for
    # a few steps; f moves by ~0.09 mN around t = 4 ms (1 ms -> 0.5 ms). After it, by < 1e-3
    # mN (measured 8e-4), against a 2 mN reference.
    assert d_all[0][0] < 0.15, d_all[0]
    assert d_late[0][0] < 2e-3, d_late[0]
    # The error is C1 dt + C2 dt^2 + ..., so the ratio of successive differences lies in [2, 4]
    # (pre-asymptotic) and tends to 2. The outputs f, f-hat, delta-hat are first order already
    # (measured 1.8 ... 2.0); u and h carry an offset from the start-up in the direction
    # d_p u - h that f does not see (measured ratio 2.9 -> 2.6 -> ... as dt halves), and the
    # integral of e is second order (ratio 4).
    outputs = [STATES.index(n) for n in ("f", "f_hat", "delta_hat")]
    assert 1.6 < d_all[0][0] / d_all[1][0] < 2.5
    ratio = d_late[0] / d_late[1]
    assert np.all((ratio[outputs] > 1.6) & (ratio[outputs] < 2.5)), ratio
    assert np.all((ratio > 1.6) & (ratio < 4.4)), ratio


# --- 3. vmap equals a loop ---------------------------------------------------------------------


def test_vmap_equals_python_loop():
    """One batch varying the parameter set (plant = model), k1, k2, theta and the disturbance
    gain at once (Euler steps: batching does not depend on the integrator, and one stage compiles
    several times faster than six)."""
    cases = [(1, 120.0, 100.0, 8.8, 1.0), (4, 80.0, 100.0, 8.8, 3.0),
             (1, 160.0, 60.0, 9.5, 0.5), (4, 120.0, 140.0, 8.0, 2.0)]  # fmt: skip
    params, scenarios = [], []
    for n, k1, k2, theta, G in cases:
        params.append(
            LoopParams.create(
                parameter_set(n),
                observer=ObserverGains.create(theta),
                controller=ControllerGains.create(k1=k1, k2=k2),
            )
        )
        scenarios.append(Scenario.create(Squdel.create(), PaperDisturbance.create(G)))
    st = SimSettings(t_end=2.0, method="euler")
    loop = [simulate(p, s, st) for p, s in zip(params, scenarios, strict=True)]
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    batched = jax.vmap(lambda p, s: simulate(p, s, st))(stack(params), stack(scenarios))
    for i, one in enumerate(loop):
        for name in ("f", "e", "u", "h", "h_hat", "delta_hat", "sigma2"):
            # same arithmetic, batched: XLA may vectorise transcendentals differently (a few
            # ulps) over 2000 steps: rounding.rounding_atol
            a, b = np.asarray(batched[name])[i], np.asarray(one[name])
            np.testing.assert_allclose(a, b, rtol=0, atol=rounding_atol(b, st))
        assert int(batched.nonfinite_step[i]) == -1
    # and the batch really differs between members (the test is not vacuous)
    assert np.abs(np.asarray(batched["f"])[0] - np.asarray(batched["f"])[1]).max() > 1e-2


# --- 4. no recompilation on new values ---------------------------------------------------------


def test_new_parameter_values_do_not_recompile():
    from piezojax.sim.run import _run_compiled

    st = SimSettings(t_end=0.5, method="euler")  # the cache does not depend on the integrator
    sc = Scenario.create(Squdel.create(), PaperDisturbance.create(1.0))
    simulate(LoopParams.create(parameter_set(1)), sc, st)
    size = _run_compiled._cache_size()
    outs = []
    for n, k1, G in ((1, 130.0, 2.0), (2, 90.0, 1.0), (3, 120.0, 0.5), (4, 60.0, 3.0)):
        p = LoopParams.create(parameter_set(n), controller=ControllerGains.create(k1=k1))
        s = Scenario.create(Squdel.create(kappa=0.1), PaperDisturbance.create(G), f0=1.6)
        outs.append(np.asarray(simulate(p, s, st)["f"]))
    assert _run_compiled._cache_size() == size
    assert np.abs(outs[0] - outs[1]).max() > 1e-3  # new values were used
    # a new static setting does compile (the counter works)
    simulate(LoopParams.create(parameter_set(1)), sc, st.replace(t_end=0.25))
    assert _run_compiled._cache_size() == size + 1


# --- 8. past the barrier: finite or reported, never silent NaN ---------------------------------


def _never_silent_nan(traj):
    finite = all(np.all(np.isfinite(np.asarray(v))) for v in traj.signals.values())
    assert finite or int(traj.nonfinite_step) >= 0


@pytest.mark.parametrize("mode", ["sampled", pytest.param("paper", marks=pytest.mark.slow)])
def test_estimate_feedback_leaves_the_barrier_and_stays_finite(mode):
    """The letter's (36) as printed (f-hat in e and in a1 f): e(0) = f-hat(0) - f^d(0) = -2 is
    outside (-l, l), (l^2 - e^2) < 0 flips both saturations and the loop runs away. SPEC §6.5
    quotes f(10) ≈ -100 mN, u(10) ≈ -363 V: that is the clean (sampled, Ts = dt = 1 ms) loop;
    the published wiring runs away further (f(10) ≈ -750 mN). Both stay finite."""
    params = LoopParams.create(parameter_set(1), controller=ControllerGains.create(
        feedback="estimate"))  # fmt: skip
    sc = Scenario.create(Squdel.create(), PaperDisturbance.create(1.0))
    traj = simulate(params, sc, SimSettings(mode=mode))
    _never_silent_nan(traj)
    assert int(traj.nonfinite_step) == -1
    m = trajectory_metrics(traj, params.controller.l)
    assert not bool(m["barrier_held"])
    # the measured e leaves (-l, l) within the first 0.1 s (the controller's e is outside at 0)
    assert float(m["first_violation_time"]) < 0.1
    if mode == "sampled":  # SPEC quotes these to 2-3 digits
        assert float(traj["f"][-1]) == pytest.approx(-100.0, rel=0.01)
        assert float(traj["u"][-1]) == pytest.approx(-363.0, rel=0.01)
    else:
        assert float(traj["f"][-1]) < -100.0


@pytest.mark.parametrize("f0", [2.0 + 0.65, 3.0, -1.0])  # at the barrier, beyond it, far below
def test_start_outside_barrier_finite_or_reported(f0):
    params = LoopParams.create(parameter_set(1))
    sc = Scenario.create(Squdel.create(), PaperDisturbance.create(1.0), f0=f0)
    st = SimSettings(t_end=2.0, dt=1e-3, Ts=2e-3, mode="sampled")
    try:
        traj = simulate(params, sc, st)
    except SimulationDiverged:
        traj = simulate(params, sc, st, check=False)
        assert int(traj.nonfinite_step) >= 0
    _never_silent_nan(traj)
    assert not bool(trajectory_metrics(traj, params.controller.l)["barrier_held"])
    assert np.all(np.isfinite(np.asarray(traj["sigma2_arg"])))


def test_overflow_is_reported_not_silent():
    """A disturbance of 1e300 mN/s overflows the state in the first steps; e^2 = inf makes the
    barrier's (l^2 - e^2) = -inf and e/(l^2 - e^2) NaN. The step is refused, recorded, and
    ``simulate`` raises."""
    params = LoopParams.create(parameter_set(1))
    sc = Scenario.create(Squdel.create(), Constant.create(1e300))
    st = SimSettings(t_end=0.5)
    with pytest.raises(SimulationDiverged, match="non-finite"):
        simulate(params, sc, st)
    traj = simulate(params, sc, st, check=False)
    n = int(traj.nonfinite_step)
    assert 0 <= n < 10
    # the state froze at the last finite one: every returned signal is finite
    for name, val in traj.signals.items():
        assert np.all(np.isfinite(np.asarray(val))), name
    assert not bool(trajectory_metrics(traj, params.controller.l)["finite"])
    # under vmap the same is reported per member, and check_finite-style raising happens outside
    batched = jax.vmap(lambda G: simulate(params, Scenario.create(
        Squdel.create(), Constant.create(G)), st))(jnp.array([1.0, 1e300]))  # fmt: skip
    np.testing.assert_array_equal(np.asarray(batched.nonfinite_step) >= 0, [False, True])
