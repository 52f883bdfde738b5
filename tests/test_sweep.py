"""The sweep engine: online metrics equal those of stored trajectories, chunked equals unchunked,
vmap equals a loop, sharding over 4 forced CPU devices equals one device (in a subprocess), grid
values land where they should, and ``piezojax sweep`` writes its files. Short horizons and the
Euler method keep compiles small: the identities do not depend on the integrator."""

import contextlib
import csv
import dataclasses
import io
import json
import os
import pathlib
import subprocess
import sys
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from rounding import rounding_rtol

from piezojax import cli, simulate, trajectory_metrics
from piezojax.config.common import ConfigError
from piezojax.config.sweep import parse_sweep_config
from piezojax.studies.scenarios import (
    DisturbanceFamily,
    PlantUncertainty,
    ScenarioDistribution,
    draw,
    noise_sequence,
    scenario_key,
)
from piezojax.studies.sweep import (
    METRIC_NAMES,
    SweepSpec,
    bytes_per_scenario,
    chunk_size,
    evaluate_one,
    online_metrics,
    probability_map,
    replay,
    reproduce,
    result_bytes_per_scenario,
    run_sweep,
    summarize,
)

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.toml"

SWEEP = """
[sweep]
seed = 3
draws = 3
chunk = 5

[[sweep.axis]]
name = "disturbance.gain"
values = [1.0, 3.0]

[[sweep.axis]]
name = "plant.k_ob"
values = [0.2, 0.4]

[sweep.scenarios]
noise_std = 0.02

[sweep.scenarios.disturbance]
family = "mixed"
pulse_amplitude = [-8.0, 8.0]

[sweep.scenarios.plant]
uncertainty = 0.2
names = ["k_ob", "A", "d_p"]
"""


def sweep_text() -> str:
    text = PAPER.read_text()
    for old, new in (("t_end = 10.0", "t_end = 0.3"), ('method = "dopri5"', 'method = "euler"')):
        assert old in text
        text = text.replace(old, new)
    return text + SWEEP


@pytest.fixture(scope="module")
def sweep_config():
    return parse_sweep_config(tomllib.loads(sweep_text()))


@pytest.fixture(scope="module")
def chunked(sweep_config):
    config, spec = sweep_config
    return run_sweep(spec, config.params, config.scenario, config.settings, mesh=None)


def assert_columns_equal(a, b, names=METRIC_NAMES, rtol=1e-12):
    # two programs over the sweep's 300 euler steps: rtol >= rounding.rounding_rtol (2.7e-13)
    # of a metric's scale, the column's largest finite value (entries near 0: u_min, ...)
    for k in names:
        x, y = np.asarray(a[k], float), np.asarray(b[k], float)
        scale = np.max(np.abs(y[np.isfinite(y)]), initial=0.0)
        np.testing.assert_allclose(x, y, rtol=rtol, atol=rtol * scale, err_msg=k)


@pytest.mark.slow
def test_online_metrics_equal_trajectory_metrics():
    config, _ = parse_sweep_config(tomllib.loads(sweep_text()))
    dist = ScenarioDistribution(DisturbanceFamily("mixed"), PlantUncertainty(0.2), 0.05, 0.5)
    d = draw(scenario_key(0, 1), dist, config.params, config.scenario, 0.3)
    s = config.settings
    traj = simulate(d.params, d.scenario, s, noise_sequence(d, s.n_steps + 1))
    u_lim = 0.5 * float(jnp.max(jnp.abs(traj["u"])))  # half the peak: a non-zero excess
    ref = trajectory_metrics(traj, config.params.controller.l, u_limit=u_lim)
    om = jax.jit(online_metrics, static_argnames=("settings", "block"))
    got = om(d.params, d.scenario, s, d.noise_std, d.noise_key, block=30, u_limit=u_lim)
    assert float(ref["voltage_excess"]) > 0 and float(ref["ise_u_dot"]) > 0
    for k in ref:
        if k in got:  # iae, ise, ise_u_dot, ...: of one-signed integrands that two programs
            # compute (rounding.rounding_rtol, x2 for squares), summed in another order (n ulps)
            rtol = 2 * rounding_rtol(s) + s.n_steps * np.finfo(float).eps
            np.testing.assert_allclose(float(got[k]), float(ref[k]), rtol=rtol, err_msg=k)
    # the same maximum of the same u, computed by two programs: bitwise under the per-thunk
    # runtime, not with the small-loop kernels (xla_flags): |max|a| - max|b|| <= max|a - b|
    want = float(jnp.max(jnp.abs(traj["u"])))
    assert float(got["max_abs_u"]) == pytest.approx(want, rel=rounding_rtol(s))
    # the smooth maximum bounds max|e|/l from above, within log(N + 1)/beta
    r = float(ref["max_abs_e"]) / float(config.params.controller.l)
    assert r <= float(got["soft_max_ratio"]) <= r + np.log(s.n_steps + 1) / 50.0


def test_chunked_equals_unchunked_and_vmap_equals_loop(sweep_config, chunked):
    config, spec = sweep_config
    assert chunked.chunk == 5 and spec.n_scenarios == 12  # 3 chunks, the last one padded
    whole = run_sweep(dataclasses.replace(spec, chunk=12), config.params, config.scenario,
                      config.settings, mesh=None)  # fmt: skip
    assert whole.chunk == 12
    assert_columns_equal(chunked.columns, whole.columns)
    cells = jnp.asarray(spec.cell_values())
    one = jax.jit(evaluate_one, static_argnums=(0, 2, 5))
    for i in range(spec.n_scenarios):
        m = one(spec.seed, jnp.int32(i), spec, config.params, config.scenario, config.settings,
                cells)  # fmt: skip
        for k in METRIC_NAMES:
            col = np.asarray(chunked.columns[k], float)  # as assert_columns_equal
            atol = 1e-12 * np.max(np.abs(col[np.isfinite(col)]), initial=0.0)
            np.testing.assert_allclose(float(m[k]), col[i], rtol=1e-12, atol=atol,
                                       err_msg=f"{k} of scenario {i}")  # fmt: skip
    # the sweep is not trivial: some scenarios hold the barrier and some break it
    held = chunked.columns["barrier_held"]
    assert held.any() and not held.all()


def test_grid_values_land_in_the_draws(sweep_config, chunked):
    config, spec = sweep_config
    c = chunked.columns
    np.testing.assert_array_equal(c["disturbance.gain"], c["grid.disturbance.gain"])
    ratio = c["plant.k_ob"] / c["grid.plant.k_ob"]  # the grid sets the nominal, ±20 % around it
    assert np.all(np.abs(ratio - 1) <= 0.2 + 1e-12)
    np.testing.assert_array_equal(c["plant.p"], float(config.params.plant.p))  # not perturbed
    # common random numbers: draw r is the same in every cell (same relative perturbation)
    r = ratio.reshape(spec.n_cells, spec.draws)
    np.testing.assert_allclose(r, np.broadcast_to(r[0], r.shape), rtol=1e-12)
    np.testing.assert_array_equal(c["cell"], np.repeat(np.arange(4), 3))


def test_summary_and_map(sweep_config, chunked):
    _, spec = sweep_config
    s = summarize(chunked)
    held = chunked.columns["barrier_held"] & chunked.columns["finite"]
    assert s["overall"]["p_barrier_held"] == held.mean()
    assert s["overall"]["n_failed"] == len(s["overall"]["failing"]) == int((~held).sum())
    lo, hi = s["overall"]["p_barrier_held_95ci"]
    assert lo <= held.mean() <= hi
    p = probability_map(chunked)
    assert p.shape == (2, 2)
    np.testing.assert_allclose(p.reshape(-1), [c["p_barrier_held"] for c in s["cells"]])
    assert s["run"]["scenario_seconds_per_second"] > 0
    q = s["overall"]["max_abs_e"]
    assert q["q50"] <= q["q90"] <= q["q99"] <= q["max"] == chunked.columns["max_abs_e"].max()


@pytest.mark.slow
def test_reproduce_matches_the_row(sweep_config, chunked):
    config, spec = sweep_config
    i = int(np.argmax(chunked.columns["max_abs_e"]))
    d, noise = reproduce(spec, config.params, config.scenario, config.settings, i)
    traj = simulate(d.params, d.scenario, config.settings, noise, check=False)
    m = trajectory_metrics(traj, config.params.controller.l)
    # two programs: rounding.rounding_rtol times the growth (>= 1) of a perturbation in this run
    # (the row of the largest error may break the barrier, where a perturbation grows), that
    # of e(0) moved by 1e-7 of max|e|
    e = np.asarray(traj["e"])
    eta = 1e-7 * np.max(np.abs(e))
    sc = dataclasses.replace(d.scenario, f0=d.scenario.f0 + eta)
    moved = np.asarray(simulate(d.params, sc, config.settings, noise, check=False)["e"])
    growth = max(1.0, float(np.max(np.abs(moved - e))) / eta)
    want = chunked.columns["max_abs_e"][i]
    rtol = growth * rounding_rtol(config.settings)
    np.testing.assert_allclose(float(m["max_abs_e"]), want, rtol=rtol)


@pytest.mark.slow
def test_replay_equals_reproduce_then_simulate(sweep_config, chunked):
    """The sweep's figures replay its worst scenarios in one vmapped program (``replay``): each
    row equals ``reproduce`` + ``simulate`` of that index, to the tolerance of the test above."""
    config, spec = sweep_config
    worst = np.argsort(-chunked.columns["max_abs_e"])[:2]
    got = replay(spec, config.params, config.scenario, config.settings, worst)
    for j, i in enumerate(worst):
        d, noise = reproduce(spec, config.params, config.scenario, config.settings, int(i))
        e = np.asarray(simulate(d.params, d.scenario, config.settings, noise, check=False)["e"])
        eta = 1e-7 * np.max(np.abs(e))
        sc = dataclasses.replace(d.scenario, f0=d.scenario.f0 + eta)
        moved = np.asarray(simulate(d.params, sc, config.settings, noise, check=False)["e"])
        growth = max(1.0, float(np.max(np.abs(moved - e))) / eta)
        tol = growth * rounding_rtol(config.settings) * np.max(np.abs(e))
        np.testing.assert_allclose(got["e"][j], e, rtol=0, atol=tol)


def test_chunk_size_from_memory_budget_is_horizon_independent(sweep_config):
    config, spec = sweep_config
    s = config.settings
    long = s.replace(t_end=100.0)
    assert bytes_per_scenario(s, spec, 8) == bytes_per_scenario(long, spec, 8)
    spec = dataclasses.replace(spec, chunk=None, memory_mb=1.0, draws=10_000)
    c = chunk_size(long, spec, 8, 4)
    assert c % 4 == 0 and c * bytes_per_scenario(long, spec, 8) <= 1.0 * 2**20 + 4 * 2**16


SHARDED = r"""
import os, sys, json
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np, tomllib
sys.path.insert(0, sys.argv[1])
from test_sweep import sweep_text
from piezojax.config.sweep import parse_sweep_config
from piezojax.studies.sweep import run_sweep, batch_mesh, METRIC_NAMES
config, spec = parse_sweep_config(tomllib.loads(sweep_text()))
one = run_sweep(spec, config.params, config.scenario, config.settings, mesh=None)
import dataclasses
spec4 = dataclasses.replace(spec, chunk=8)
four = run_sweep(spec4, config.params, config.scenario, config.settings, mesh=batch_mesh())
def rel(a, b):  # |a - b| relative to max(|a|, 1): the metrics range from 1e-3 to 1e5
    a, b = a.astype(float), b.astype(float)
    return np.where(np.isfinite(a), np.abs(a - b) / np.maximum(np.abs(a), 1.0), 0.0)
diff = max(float(np.nanmax(rel(one.columns[k], four.columns[k]))) for k in METRIC_NAMES)
same_inf = all(np.array_equal(~np.isfinite(one.columns[k].astype(float)),
                              ~np.isfinite(four.columns[k].astype(float))) for k in METRIC_NAMES)
exact = all(np.array_equal(one.columns[k], four.columns[k], equal_nan=True) for k in METRIC_NAMES)
print(json.dumps(dict(devices=len(jax.devices()), n_devices=four.n_devices, chunk=four.chunk,
                      max_rel_diff=diff, same_inf=same_inf, exact=exact,
                      max_abs_e=one.columns["max_abs_e"].tolist())))
"""


@pytest.mark.slow
def test_sharded_over_four_cpu_devices_equals_one_device(chunked):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    proc = subprocess.run([sys.executable, "-c", SHARDED, str(ROOT / "tests")], env=env,
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    assert r["devices"] == 4 and r["n_devices"] == 4 and r["chunk"] == 8
    assert r["same_inf"] and r["max_rel_diff"] <= 1e-12, r
    # and equal to this process's single-device run
    np.testing.assert_allclose(r["max_abs_e"], chunked.columns["max_abs_e"], rtol=1e-12)


def test_bad_sweep_configs_name_the_key():
    base = PAPER.read_text()
    cases = [
        ("", "missing section [sweep]"),
        ("[sweep]\ndraws = 0\n", "draws"),
        ("[sweep]\nfoo = 1\n", "sweep.foo"),
        ('[sweep]\n[[sweep.axis]]\nname = "plant.kob"\nvalues = [1.0]\n', "plant.kob"),
        ('[sweep]\n[[sweep.axis]]\nname = "disturbance.omega"\nvalues = [1.0]\n', "omega"),
        ('[sweep]\n[[sweep.axis]]\nname = "observer.theta"\n', "sweep.axis[0].start"),
        ('[sweep]\n[[sweep.axis]]\nname = "a.b"\nvalues = [1.0]\n', "section"),
        ("[sweep]\nblock = 7\n", "divide"),
        ('[sweep.scenarios.disturbance]\nfamily = "x"\n', "family"),
    ]
    for extra, needle in cases:
        with pytest.raises(ConfigError) as err:
            parse_sweep_config(tomllib.loads(base + "\n" + extra))
        assert needle in str(err.value), (needle, str(err.value))


def run_cli(*argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def test_cli_sweep_writes_its_files(tmp_path, chunked):
    config = tmp_path / "sweep.toml"
    config.write_text(sweep_text())
    out = tmp_path / "out"
    rc, stdout, stderr = run_cli("sweep", config, "--out", out)
    assert rc == 0, stderr
    assert "swept 12 scenarios" in stdout and "P(|e| < l held)" in stdout
    for name in ("sweep.csv", "summary.json", "config.toml", "p_barrier.png", "histograms.png",
                 "worst.png"):  # fmt: skip
        assert (out / name).stat().st_size > 0, name
    rows = list(csv.DictReader((out / "sweep.csv").open()))
    assert len(rows) == 12
    assert list(rows[0])[:5] == ["index", "cell", "draw", "grid.disturbance.gain",
                                 "grid.plant.k_ob"]  # fmt: skip
    np.testing.assert_allclose([float(r["max_abs_e"]) for r in rows],
                               chunked.columns["max_abs_e"], rtol=1e-10)  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run"]["n_scenarios"] == 12 and len(summary["cells"]) == 4
    assert (out / "config.toml").read_text() == sweep_text()
    # a second run refuses the non-empty directory
    rc, _, stderr = run_cli("sweep", config, "--out", out)
    assert rc == 2 and "already exists" in stderr


@pytest.mark.slow
def test_compiled_memory_is_flat_in_the_horizon(sweep_config):
    """XLA's own accounting: the chunk's temporaries do not grow with the horizon."""
    from piezojax.studies.sweep import make_chunk_fn

    config, spec = sweep_config
    sizes = []
    for t_end in (0.3, 3.0):
        s = config.settings.replace(t_end=t_end)
        fn = make_chunk_fn(spec, s, None)
        c = fn.lower(jnp.arange(5, dtype=jnp.int32), config.params, config.scenario,
                     jnp.asarray(spec.cell_values())).compile()  # fmt: skip
        mem = c.memory_analysis()
        sizes.append(mem.temp_size_in_bytes + mem.output_size_in_bytes)
    assert sizes[1] <= 1.1 * sizes[0], sizes


def test_counts_and_budgets_are_refused_with_one_wording():
    base = PAPER.read_text() + "\n[sweep]\n"

    def message(extra):
        with pytest.raises(ConfigError) as err:
            parse_sweep_config(tomllib.loads(base + extra))
        return str(err.value)

    # draws < 1 is one condition, one message, as for chunk and block; seeds may be 0
    for v in (-1, 0):
        assert message(f"draws = {v}\n") == f"'sweep.draws' must be an integer >= 1, got {v}"
        assert message(f"chunk = {v}\n") == f"'sweep.chunk' must be an integer >= 1, got {v}"
    assert message("seed = -1\n") == "'sweep.seed' must be an integer >= 0, got -1"
    # a NaN budget sized nothing (int(nan)); <= 0 sized one-scenario chunks silently
    assert message("memory_mb = nan\n") == "'sweep.memory_mb' must be a finite number, got nan"
    for v in (0, -5.0):
        assert message(f"memory_mb = {v}\n") == f"'sweep.memory_mb' must be > 0, got {v!r}"
    with pytest.raises(ValueError, match="memory_mb must be > 0"):
        SweepSpec(memory_mb=0.0)


def test_results_estimate_counts_every_column(sweep_config, chunked):
    _, spec = sweep_config
    # every column of the result, 8 bytes, three copies (result, float copy, CSV table)
    assert result_bytes_per_scenario(spec) >= 3 * 8 * len(chunked.columns)


def test_a_long_sweep_says_how_long_after_its_first_chunk(sweep_config, chunked):
    config, spec = sweep_config  # chunked's spec and settings: its compiled chunk is reused
    with pytest.warns(UserWarning, match=r"this sweep of 12 scenarios will take about .* more at "):
        again = run_sweep(spec, config.params, config.scenario, config.settings, mesh=None,
                          long_run_s=0.0)  # fmt: skip
    assert_columns_equal(again.columns, chunked.columns, rtol=0.0)  # the same program: bitwise
