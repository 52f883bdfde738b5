"""Sensor delay (issue 5): the observer and controller see $y = f(t - dT)$ + noise, d an integer
number of sample periods. A zero delay is today's loop exactly; the sampled mode with a delay
agrees with the independent SciPy loop of ``reference_loop.py``; delays vmap; sweeps grid over
them. Only the comparison with the SciPy loop needs DOPRI5; the rest runs Euler steps (a delay
does not depend on the integrator, and one stage compiles several times faster than six)."""

import dataclasses
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference_loop import SINES, _sines, sampled_reference
from rounding import rounding_atol, rounding_rtol

from piezojax import (
    LoopParams,
    PaperDisturbance,
    Scenario,
    SimSettings,
    Squdel,
    SumOfSines,
    parameter_set,
    simulate,
    trajectory_metrics,
)
from piezojax.config.common import ConfigError
from piezojax.config.scenarios import distribution_from_table
from piezojax.config.sweep import parse_sweep_config
from piezojax.sim.run import online_metrics
from piezojax.studies.scenarios import (
    PlantUncertainty,
    ScenarioDistribution,
    draw,
    scenario_key,
)
from piezojax.studies.sweep import (
    SweepSpec,
    reproduce,
    run_sweep,
)

Z0 = [1.5, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0]


def _paper():
    return LoopParams.create(parameter_set(1)), Scenario.create(
        Squdel.create(), PaperDisturbance.create()
    )


@pytest.mark.parametrize("mode", [pytest.param("paper", marks=pytest.mark.slow), "sampled"])
def test_zero_delay_is_the_undelayed_loop_exactly(mode):
    params, sc = _paper()
    st = SimSettings(t_end=0.1, dt=1e-3, mode=mode, method="euler",
                     Ts=None if mode == "paper" else 2e-3)  # fmt: skip
    noise = 0.01 * jax.random.normal(jax.random.PRNGKey(0), (st.n_steps + 1,))
    ref = simulate(params, sc, st, noise)
    for delay in (None, 0):
        got = simulate(params, sc, st.replace(max_delay=3), noise, delay=delay)
        for k, v in ref.signals.items():
            # another program (the delay buffer): rounding only (rounding.rounding_atol)
            np.testing.assert_allclose(np.asarray(got[k]), np.asarray(v), rtol=0,
                                       atol=rounding_atol(v, st), err_msg=k)  # fmt: skip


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


# --- against the independent sampled loop of reference_loop.py, with a delayed sensor --------


def test_sampled_delay_matches_independent_reference():
    """Set 1 without Gamma (smooth within samples), Ts = 10 ms, a 2-sample (20 ms) delay."""
    P = dataclasses.replace(parameter_set(1), Gamma=jnp.zeros(()))
    params = LoopParams.create(P)
    sc = Scenario.create(Squdel.create(), SumOfSines.create(**SINES))
    st = SimSettings(t_end=0.5, dt=1e-3, Ts=1e-2, mode="sampled", max_delay=4)
    traj = simulate(params, sc, st, delay=2)
    ref, _ = sampled_reference(params, lambda t, _: _sines(t), Z0, st.Ts, st.n_steps, delay=2)
    names = ("f", "h", "u", "f_hat", "h_hat", "delta_hat", "int_e")
    z = np.stack([np.asarray(traj[n]) for n in names], axis=1)
    err = np.abs(z - ref).max(axis=0)
    assert err.max() < 1e-8, dict(zip(names, err, strict=True))
    # and the delay matters: the undelayed loop is far from this reference
    z0 = np.stack([np.asarray(simulate(params, sc, st, delay=0)[n]) for n in names], axis=1)
    assert np.abs(z0 - ref).max() > 1e-3


def test_paper_mode_delay_changes_the_error_and_vmaps():
    params, sc = _paper()
    st = SimSettings(t_end=0.2, dt=1e-3, method="euler", max_delay=5, save=("e", "f"))
    run = jax.jit(lambda d: simulate(params, sc, st, delay=d, check=False).signals)
    batched = jax.vmap(run)(jnp.arange(6, dtype=jnp.int32))
    for d in range(6):
        one = simulate(params, sc, st, delay=d)
        for k in st.save:
            want = np.asarray(one[k])  # batched against one: rounding (rounding.rounding_atol)
            np.testing.assert_allclose(batched[k][d], want, rtol=0, atol=rounding_atol(want, st))
    e0, e5 = np.asarray(batched["e"][0]), np.asarray(batched["e"][5])
    assert np.abs(e0 - e5).max() > 1e-3


def test_online_metrics_with_delay_equal_trajectory_metrics():
    params, sc = _paper()
    st = SimSettings(t_end=0.2, dt=1e-3, method="euler", max_delay=3)
    om = jax.jit(online_metrics, static_argnames=("settings", "block"))
    got = om(params, sc, st, block=20, delay=3)
    want = trajectory_metrics(simulate(params, sc, st, delay=3), float(params.controller.l))
    # two programs: |e| differs by <= rounding_rtol(st) max|e| (rounding.rounding_atol), so
    # max|e| by that, and iae by t_end times that plus its sum's rounding (n_steps ulps)
    tol = rounding_rtol(st) * float(want["max_abs_e"])
    np.testing.assert_allclose(float(got["max_abs_e"]), float(want["max_abs_e"]), rtol=0, atol=tol)
    tol_iae = st.t_end * tol + st.n_steps * np.finfo(float).eps * float(want["iae"])
    np.testing.assert_allclose(float(got["iae"]), float(want["iae"]), rtol=0, atol=tol_iae)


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


@pytest.mark.slow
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
    # the sweep's program against simulate: max|e| to rounding (rounding.rounding_rtol)
    np.testing.assert_allclose(float(m["max_abs_e"]), c["max_abs_e"][5], rtol=rounding_rtol(st))
    # paired: the same draw in every cell, only the delay differs
    np.testing.assert_array_equal(c["plant.A"][0::2], c["plant.A"][0])
    with pytest.raises(ConfigError, match="sensor"):
        parse_sweep_config(tomllib.loads(text + SWEEP.replace("sensor.delay", "sensor.lag")))
