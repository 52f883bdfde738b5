"""Sensor delay (issue 5): the observer and controller see $y = f(t - dT)$ + noise, d an integer
number of sample periods. A zero delay is today's loop exactly; the sampled mode with a delay
agrees with an independent SciPy reference written here; delays vmap; sweeps grid over them."""

import dataclasses
import math
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from piezojax import (
    LoopParams,
    PaperDisturbance,
    Scenario,
    SimSettings,
    Squdel,
    SumOfSines,
    observer_gain,
    parameter_set,
    simulate,
    trajectory_metrics,
)
from piezojax.config import ConfigError
from piezojax.scenarios import (
    PlantUncertainty,
    ScenarioDistribution,
    distribution_from_table,
    draw,
    scenario_key,
)
from piezojax.sweep import SweepSpec, online_metrics, parse_sweep_config, reproduce, run_sweep

SINES = dict(amplitudes=(0.5, 0.3), omegas=(2.0, 5.0), phases=(0.1, 0.4), offset=1.0)
Z0 = [1.5, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0]


def _paper():
    return LoopParams.create(parameter_set(1)), Scenario.create(
        Squdel.create(), PaperDisturbance.create()
    )


@pytest.mark.parametrize("mode", ["paper", "sampled"])
def test_zero_delay_is_the_undelayed_loop_exactly(mode):
    params, sc = _paper()
    st = SimSettings(t_end=0.1, dt=1e-3, mode=mode, Ts=None if mode == "paper" else 2e-3)
    noise = 0.01 * jax.random.normal(jax.random.PRNGKey(0), (st.n_steps + 1,))
    ref = simulate(params, sc, st, noise)
    for delay in (None, 0):
        got = simulate(params, sc, st.replace(max_delay=3), noise, delay=delay)
        for k, v in ref.signals.items():
            np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(v), err_msg=k)


def test_invalid_delays_raise():
    params, sc = _paper()
    st = SimSettings(t_end=0.01, max_delay=3)
    with pytest.raises(ValueError, match="max_delay = 3"):
        simulate(params, sc, st, delay=4)
    with pytest.raises(ValueError, match="max_delay = 0"):
        simulate(params, sc, st.replace(max_delay=0), delay=1)
    with pytest.raises(ValueError, match="integer"):
        simulate(params, sc, st, delay=1.5)
    with pytest.raises(ValueError, match="max_delay"):
        SimSettings(max_delay=-1)
    with pytest.raises(ValueError, match="sensor.delay"):
        SweepSpec(axes=(("sensor.delay", (0, 1.5)),))
    with pytest.raises(ValueError, match="delay_max"):
        ScenarioDistribution(delay_max=-2)


# --- an independent sampled loop with a delayed sensor (SPEC §5 + the delay) -----------------


def _coefficients(P):
    d = {k: float(getattr(P, k)) for k in ("alpha1", "alpha2", "d_p", "p", "c_ob", "k_ob")}
    e2 = d["alpha2"] + d["p"] * d["c_ob"]
    e1 = d["alpha1"] + d["p"] * d["k_ob"]
    return dict(a1=e1 / e2, a2=d["d_p"] * d["c_ob"] / e2, a3=d["d_p"] * d["k_ob"] / e2,
                a4=d["c_ob"] / e2, a5=d["k_ob"] / e2, A=float(P.A), B=float(P.B),
                G=float(P.Gamma))  # fmt: skip


def _bouc_wen(c, h, v):
    return c["A"] * v - c["B"] * abs(v) * h - c["G"] * v * abs(h)


def _sat(s, L, M):
    if abs(s) <= L:
        return s
    c = math.pi / (2 * (M - L))
    return math.copysign(L + math.tanh(c * (abs(s) - L)) / c, s)


def _squdel(t, kappa=0.09):
    s, c = math.sin(t), math.cos(t)
    d = c * c + kappa**2 * s * s
    return c / math.sqrt(d) + 1.0, -(kappa**2) * s / (d * math.sqrt(d))


def _sines(t):
    a, w, p = SINES["amplitudes"], SINES["omegas"], SINES["phases"]
    return SINES["offset"] + sum(
        ai * math.sin(wi * t + pi) for ai, wi, pi in zip(a, w, p, strict=True)
    )


def delayed_reference(params, Ts, n_samples, delay):
    """States at the samples: at $t_k$ the sensor gives $y_k = f(t_{k-d})$ ($f_0$ for k < d),
    held over $[t_k, t_{k+1})$ for the controller (e, its $a_1 f$ term), the observer's
    innovation and $\\int e$; plant and observer by ``solve_ivp`` (DOP853, 1e-12)."""
    cp, cm = _coefficients(params.plant), _coefficients(params.model)
    g = {k: float(getattr(params.controller, k)) for k in ("l", "k1", "k2", "L1", "M1", "L2", "M2")}
    K1, K2, K3 = (float(x) for x in observer_gain(params.observer))
    z = np.array(Z0, dtype=float)
    v_prev = 0.0
    zs = [z.copy()]
    for k in range(n_samples):
        tk = k * Ts
        f, h, u, fh, hh, dh, ie = z
        y = zs[max(k - delay, 0)][0]
        fd, fd_rate = _squdel(tk)
        e, eps = y - fd, fh - y
        hh_rate = _bouc_wen(cm, hh, v_prev) - K2 * eps
        gap = g["l"] ** 2 - e * e
        s1 = _sat(-gap * g["k1"] * e, g["L1"], g["M1"])
        s2 = _sat(-g["k2"] * e / gap, g["L2"], g["M2"])
        ff = cm["a1"] * y - cm["a3"] * u + cm["a4"] * hh_rate + cm["a5"] * hh + fd_rate
        v = (s1 + s2 + ff - dh) / cm["a2"]

        def rhs(t, s, v=v, y=y):
            f, h, u, fh, hh, dh, ie = s
            h_rate = _bouc_wen(cp, h, v)
            eps = fh - y
            hh_rate = _bouc_wen(cm, hh, v) - K2 * eps
            return [
                -cp["a1"] * f + cp["a2"] * v + cp["a3"] * u - cp["a4"] * h_rate - cp["a5"] * h
                + _sines(t),
                h_rate,
                v,
                -cm["a1"] * fh + cm["a2"] * v + cm["a3"] * u - cm["a4"] * hh_rate - cm["a5"] * hh
                + dh - K1 * eps,
                hh_rate,
                -K3 * eps,
                y - _squdel(t)[0],
            ]  # fmt: skip

        sol = solve_ivp(rhs, (tk, tk + Ts), z, method="DOP853", rtol=1e-12, atol=1e-12)
        assert sol.success, sol.message
        z = sol.y[:, -1]
        v_prev = v
        zs.append(z.copy())
    return np.array(zs)


def test_sampled_delay_matches_independent_reference():
    """Set 1 without Gamma (smooth within samples), Ts = 10 ms, a 2-sample (20 ms) delay."""
    P = dataclasses.replace(parameter_set(1), Gamma=jnp.zeros(()))
    params = LoopParams.create(P)
    sc = Scenario.create(Squdel.create(), SumOfSines.create(**SINES))
    st = SimSettings(t_end=0.5, dt=1e-3, Ts=1e-2, mode="sampled", max_delay=4)
    traj = simulate(params, sc, st, delay=2)
    ref = delayed_reference(params, st.Ts, st.n_steps, 2)
    names = ("f", "h", "u", "f_hat", "h_hat", "delta_hat", "int_e")
    z = np.stack([np.asarray(traj[n]) for n in names], axis=1)
    err = np.abs(z - ref).max(axis=0)
    assert err.max() < 1e-8, dict(zip(names, err, strict=True))
    # and the delay matters: the undelayed loop is far from this reference
    z0 = np.stack([np.asarray(simulate(params, sc, st, delay=0)[n]) for n in names], axis=1)
    assert np.abs(z0 - ref).max() > 1e-3


def test_paper_mode_delay_changes_the_error_and_vmaps():
    params, sc = _paper()
    st = SimSettings(t_end=0.2, dt=1e-3, max_delay=5, save=("e", "f"))
    run = jax.jit(lambda d: simulate(params, sc, st, delay=d, check=False).signals)
    batched = jax.vmap(run)(jnp.arange(6, dtype=jnp.int32))
    for d in range(6):
        one = simulate(params, sc, st, delay=d)
        for k in st.save:
            np.testing.assert_allclose(batched[k][d], np.asarray(one[k]), rtol=1e-12, atol=1e-14)
    e0, e5 = np.asarray(batched["e"][0]), np.asarray(batched["e"][5])
    assert np.abs(e0 - e5).max() > 1e-3


def test_online_metrics_with_delay_equal_trajectory_metrics():
    params, sc = _paper()
    st = SimSettings(t_end=0.2, dt=1e-3, method="euler", max_delay=3)
    om = jax.jit(online_metrics, static_argnames=("settings", "block"))
    got = om(params, sc, st, block=20, delay=3)
    want = trajectory_metrics(simulate(params, sc, st, delay=3), float(params.controller.l))
    for k in ("iae", "max_abs_e"):
        np.testing.assert_allclose(float(got[k]), float(want[k]), rtol=1e-12, err_msg=k)


def test_drawn_delay_leaves_the_other_draws_unchanged():
    params, sc = _paper()
    base = ScenarioDistribution(plant=PlantUncertainty(0.1), noise_std=0.01, initial_error=0.3)
    delayed = dataclasses.replace(base, delay_max=4)
    delays = []
    for i in range(40):
        a = draw(scenario_key(0, i), base, params, sc, 1.0)
        b = draw(scenario_key(0, i), delayed, params, sc, 1.0)
        assert int(a.delay) == 0
        la, lb = (
            jax.tree.leaves(dataclasses.replace(a, delay=0)),
            jax.tree.leaves(dataclasses.replace(b, delay=0)),
        )
        for x, y in zip(la, lb, strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        delays.append(int(b.delay))
    assert set(delays) == {0, 1, 2, 3, 4}
    assert distribution_from_table({"delay_max": 3}).delay_max == 3
    with pytest.raises(ConfigError, match="delay_max"):
        distribution_from_table({"delay_max": 1.5})


SWEEP = """
[sweep]
seed = 1
draws = 2

[[sweep.axis]]
name = "sensor.delay"
values = [0, 2, 5]

[sweep.scenarios.plant]
uncertainty = 0.1
"""


def test_sweep_grid_over_sensor_delay():
    text = open("configs/paper.toml").read()
    for old, new in (("t_end = 10.0", "t_end = 0.2"), ('method = "dopri5"', 'method = "euler"')):
        text = text.replace(old, new)
    config, spec = parse_sweep_config(tomllib.loads(text + SWEEP))
    assert config.settings.max_delay == 0 and spec.max_delay == 5
    res = run_sweep(spec, config.params, config.scenario, config.settings, mesh=None)
    c = res.columns
    np.testing.assert_array_equal(c["sensor.delay"], [0, 0, 2, 2, 5, 5])
    np.testing.assert_array_equal(c["grid.sensor.delay"], [0, 0, 2, 2, 5, 5])
    assert len(set(np.round(c["iae"], 12))) == 6  # the delay changes every run
    # a row re-simulates from reproduce()
    st = config.settings.replace(max_delay=5)
    d, noise = reproduce(spec, config.params, config.scenario, config.settings, 5)
    assert int(d.delay) == 5
    m = trajectory_metrics(simulate(d.params, d.scenario, st, noise, delay=int(d.delay)),
                           float(config.params.controller.l))  # fmt: skip
    np.testing.assert_allclose(float(m["max_abs_e"]), c["max_abs_e"][5], rtol=1e-12)
    # paired: the same draw in every cell, only the delay differs
    np.testing.assert_array_equal(c["plant.A"][0::2], c["plant.A"][0])
    with pytest.raises(ConfigError, match="sensor"):
        parse_sweep_config(tomllib.loads(text + SWEEP.replace("sensor.delay", "sensor.lag")))
