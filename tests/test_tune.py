"""Gain tuning: feasibility by construction, the objective, NaN-safety, gradients against
finite differences, an end-to-end run and the ``piezojax tune`` CLI. The sampled loop runs
Euler substeps over 0.4 s: what is checked does not depend on the integrator, and one stage
compiles several times faster than RK4's four (docs/tuning.md's examples run RK4)."""

import dataclasses
import math
import pathlib
import tomllib
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from rounding import derivative_atol, rounding_rtol

from piezojax.cli.app import main
from piezojax.config.common import ConfigError
from piezojax.config.simulation import load_config
from piezojax.config.tune import parse_tune_config, tuned_config
from piezojax.models.controllers import check_controller
from piezojax.models.observer import check_observer, error_eigenvalues
from piezojax.sim.metrics import trajectory_metrics
from piezojax.sim.run import simulate
from piezojax.studies.gains import ORDER, GainMap
from piezojax.studies.objective import Objective, aggregate_weights, barrier_penalty, normalisers
from piezojax.studies.scenarios import noise_sequence
from piezojax.studies.tune import Tuner, draw_set, random_search, tune

ROOT = pathlib.Path(__file__).resolve().parents[1]

#: Every set a multiple of the evaluation chunk (4): one compiled evaluation per law serves the
#: three sets, random search and the checks below.
TUNE = """
[tune]
gains = ["theta", "l_o", "k_o", "k1", "k2", "L1", "M1", "L2", "M2"]
seed = 3
iterations = 6
batch = 4
learning_rate = 0.3
eval_every = 2
chunk = 4
[tune.sets]
train = 8
validation = 4
test = 8
[tune.box]
theta = [4.0, 40.0]
l_o = [1.0, 100.0]
k_o = [0.01, 1000.0]
L1 = [1.0, 70.0]
M1 = [1.0, 80.0]
L2 = [1.0, 150.0]
M2 = [1.0, 160.0]
[tune.scenarios]
noise_std = 0.002
initial_error = [-0.8, -0.2]
[tune.scenarios.disturbance]
family = "paper"
gain = [0.5, 2.0]
pulse_time = [0.1, 0.3]
pulse_width = [0.05, 0.1]
[tune.scenarios.plant]
uncertainty = 0.1
"""


def tune_text(law="blf", t_end=0.4, extra=""):
    base = (ROOT / "configs" / "paper.toml").read_text()
    base = base.replace('mode = "paper"', 'mode = "sampled"').replace('"dopri5"', '"euler"')
    base = base.replace("t_end = 10.0", f"t_end = {t_end}")
    text = base + TUNE + extra
    if law != "blf":
        text = text.replace('kind = "blf"', f'kind = "{law}"')
        gains = {"pi_ff": '["theta", "k_p", "k_i"]', "smc_ff": '["theta", "beta", "alpha"]'}[law]
        text = text.replace('gains = ["theta", "l_o", "k_o", "k1", "k2", "L1", "M1", "L2", "M2"]',
                            f"gains = {gains}")  # fmt: skip
        for k in ("l_o", "k_o", "L1", "M1", "L2", "M2"):
            text = "\n".join(x for x in text.splitlines() if not x.startswith(f"{k} = ["))
    return text


@pytest.fixture(scope="module")
def problem():
    return parse_tune_config(tomllib.loads(tune_text()))


@pytest.fixture(scope="module")
def tuner(problem):
    """One compiled tuner for the module's tests (compiling dominates their run time)."""
    config, spec, _ = problem
    return Tuner(spec, config.params, config.scenario, config.settings)


def full_map(params, e0_max=0.4):
    """All 14 gains; the M boxes reach above the L boxes (else ``check`` refuses the box)."""
    box = dict(theta=(1.0, 50.0), l_o=(0.1, 50.0), k_o=(1e-4, 1e4), l=(0.01, 5.0),
               M1=(0.01, 1e4), M2=(0.01, 1e4))  # fmt: skip
    gm = GainMap(ORDER, tuple(box.get(n, (0.01, 5e3)) for n in ORDER), e0_max=e0_max)
    gm.check(params)
    return gm


def assert_feasible(params, e0_max):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # S not positive definite is a warning: make it fail
        check_observer(params.observer)
    check_controller(params.controller)
    c = params.controller
    assert float(c.l) > e0_max and float(c.M1) > float(c.L1) and float(c.M2) > float(c.L2)
    # S > 0 is check_observer's exact criterion l_o < theta^3/k_o (its warning is an error
    # here); the 9x9 solve for S is too ill-conditioned at the boundary to test eigenvalues
    assert np.all(error_eigenvalues(params.observer).real < 0)


def test_no_z_leaves_the_feasible_region(problem):
    config, _, _ = problem
    gm = full_map(config.params)
    rng = np.random.default_rng(0)
    zs = np.concatenate([rng.normal(0, 3, (40, gm.dim)), rng.normal(0, 1e3, (20, gm.dim)),
                         np.where(rng.random((20, gm.dim)) < 0.5, -1e300, 1e300)])  # fmt: skip
    for z in zs:
        assert_feasible(gm(config.params, jnp.asarray(z)), gm.e0_max)


def test_no_optimiser_step_leaves_the_feasible_region(problem):
    """Steps of any size, on a gradient pointing outwards, stay feasible (the map is onto the
    region's closed sub-box)."""
    config, _, _ = problem
    gm = full_map(config.params)

    # push every gain towards its lower bound or the boundary: minimise the gains themselves
    def loss(z):
        p = gm(config.params, z)
        return p.observer.theta - p.observer.k_o + p.controller.M1 + p.controller.l

    for lr in (1e-2, 1.0, 1e3, 1e8):
        opt = optax.sgd(lr)
        z = jnp.zeros(gm.dim)
        s = opt.init(z)
        for _ in range(5):
            upd, s = opt.update(jax.grad(loss)(z), s)
            z = optax.apply_updates(z, upd)
            assert_feasible(gm(config.params, z), gm.e0_max)


def test_map_inverse_and_box(problem):
    config, spec, _ = problem
    gm = spec.gains
    z0 = gm.inverse(config.params)
    p = gm(config.params, jnp.asarray(z0))
    for n in gm.names:
        src = p.observer if n in ("theta", "l_o", "k_o") else p.controller
        ref = config.params.observer if n in ("theta", "l_o", "k_o") else config.params.controller
        assert math.isclose(float(getattr(src, n)), float(getattr(ref, n)), rel_tol=1e-12), n
    # every gain stays inside its configured box
    for z in np.random.default_rng(1).normal(0, 5, (20, gm.dim)):
        q = gm(config.params, jnp.asarray(z))
        for n, (lo, hi) in zip(gm.names, gm.box, strict=True):
            src = q.observer if n in ("theta", "l_o", "k_o") else q.controller
            assert lo * (1 - 1e-12) <= float(getattr(src, n)) <= hi * (1 + 1e-12)


def test_empty_boxes_and_bad_configs_are_clear_errors():
    with pytest.raises(ConfigError, match="feasible box of k_o is empty"):
        parse_tune_config(tomllib.loads(tune_text().replace("k_o = [0.01, 1000.0]",
                                                            "k_o = [1.0, 1000.0]")))  # fmt: skip
    with pytest.raises(ConfigError, match="outside its feasible box"):
        parse_tune_config(
            tomllib.loads(tune_text().replace("L1 = [1.0, 70.0]", "L1 = [8.0, 70.0]"))
        )
    bad = [
        (tune_text().replace("[tune.sets]", "foo = 1\n[tune.sets]"), "tune.foo"),
        (tune_text().replace('"k1", ', '"k_p", '), "k_p is not read by the blf law"),
        (tune_text().replace("[tune.sets]", "schedule = 'linear'\n[tune.sets]"), "schedule"),
        (tune_text().replace("batch = 4", "batch = 40"), "exceeds the training set"),
        (tune_text().replace("theta = [4.0, 40.0]", "theta = [40.0, 4.0]"), "0 < low < high"),
        (tune_text() + "\n[tune.objective]\nweight = 1.0\n", "tune.objective.weight"),
        (tune_text().replace("[tune.box]", "[tune.box]\nk_i = [1.0, 2.0]"), "not in tune.gains"),
    ]
    for text, needle in bad:
        with pytest.raises(ConfigError, match=needle):
            parse_tune_config(tomllib.loads(text))


def test_l_stays_above_every_initial_error(problem):
    config, _, _ = problem
    gm = GainMap(("l", "k1"), ((0.01, 5.0), (1.0, 1e3)), e0_max=0.52)
    for z in (-1e300, -30.0, 0.0, 30.0):
        assert float(gm(config.params, jnp.asarray([z, 0.0])).controller.l) > 0.52


def test_barrier_penalty_and_aggregates():
    r = jnp.linspace(0.0, 1.5, 3001)
    psi = barrier_penalty(r, 0.9)
    assert float(jnp.max(jnp.abs(psi[r <= 0.9]))) == 0.0
    assert np.all(np.diff(np.asarray(psi)) >= 0) and np.all(np.isfinite(np.asarray(psi)))
    g = jax.vmap(jax.grad(lambda x: barrier_penalty(x, 0.9)))(r)
    assert np.all(np.isfinite(np.asarray(g)))
    # grows without bound towards the linear continuation point, C1 there
    s_lin = 0.95
    r_lin = 0.9 + 0.1 * s_lin
    assert float(barrier_penalty(jnp.asarray(r_lin), 0.9)) == pytest.approx(-math.log(1 - s_lin**2))
    gl = jax.grad(lambda x: barrier_penalty(x, 0.9))
    assert float(gl(jnp.asarray(r_lin - 1e-7))) == pytest.approx(
        float(gl(jnp.asarray(r_lin + 1e-7))), rel=1e-4
    )
    cost = jnp.asarray([5.0, 1.0, 3.0, 100.0, 2.0])
    ok = jnp.asarray([True, True, True, False, True])
    spec_mean = dataclasses.replace(_spec(), aggregate="mean")
    w = aggregate_weights(cost, ok, spec_mean)
    assert float(jnp.sum(w * cost)) == pytest.approx((5 + 1 + 3 + 2) / 4)
    spec_cvar = dataclasses.replace(_spec(), aggregate="cvar", cvar_alpha=0.5)
    w = aggregate_weights(cost, ok, spec_cvar)  # worst ceil(0.5 * 4) = 2 of the finite ones
    assert float(jnp.sum(w * cost)) == pytest.approx((5 + 3) / 2)


def _spec():
    return parse_tune_config(tomllib.loads(tune_text()))[1]


@pytest.mark.slow
def test_evaluate_equals_simulate_with_the_tuned_gains(problem, tuner):
    """The tuner swaps the tuned observer and controller into each drawn scenario (drawn plant
    kept), with the scenario's own noise: its metrics equal a plain simulate run."""
    config, spec, _ = problem
    s = config.settings
    draws = draw_set(spec, "validation", config.params, config.scenario, s.t_end)
    # gains near the start: a run that breaks the barrier is chaotic, and two programs'
    # rounding (fused differently) then part ways
    z = spec.gains.inverse(config.params) + np.random.default_rng(2).normal(0, 0.1, spec.gains.dim)
    m = tuner.evaluate(z, draws)
    held = np.flatnonzero(m["barrier_held"])
    assert held.size >= 2
    p = spec.gains(config.params, jnp.asarray(z))
    for i in held[:2]:
        d = jax.tree.map(lambda a, i=i: a[i], draws)
        pp = dataclasses.replace(d.params, observer=p.observer, controller=p.controller)
        tr = simulate(pp, d.scenario, s, noise_sequence(d, s.n_steps + 1))
        ref = trajectory_metrics(tr, pp.controller.l, u_limit=spec.objective.u_limit)
        # two programs' one-signed integrands (rounding.rounding_rtol, x2 for squares) summed
        # in another order (n ulps)
        rtol = 2 * rounding_rtol(s) + s.n_steps * np.finfo(float).eps
        for k in ("ise", "iae", "max_abs_e", "ise_u_dot", "voltage_excess"):
            np.testing.assert_allclose(m[k][i], float(ref[k]), rtol=rtol, err_msg=k)


@pytest.mark.slow
def test_gradient_matches_finite_differences(problem, tuner):
    config, spec, _ = problem
    s = config.settings
    draws = draw_set(spec, "train", config.params, config.scenario, s.t_end)
    batch = jax.tree.map(lambda a: a[:4], draws)
    norm = dict(ise0=1e-3, effort0=50.0)
    z = jnp.asarray(spec.gains.inverse(config.params)) + 0.1
    value, g, bad = tuner._grad_step(z, batch, norm)
    assert not np.any(np.asarray(bad))
    d = np.random.default_rng(4).normal(size=spec.gains.dim)
    d /= np.linalg.norm(d)
    h = 1e-5
    vp = tuner._grad_step(z + h * d, batch, norm)[0]
    vm = tuner._grad_step(z - h * d, batch, norm)[0]
    fd = (float(vp) - float(vm)) / (2 * h)
    assert float(jnp.dot(g, d)) == pytest.approx(fd, rel=1e-5, abs=1e-9)


@pytest.mark.slow
def test_checkpointed_blocks_give_the_same_gradient(problem, tuner):
    """``tune.checkpoint = true`` (``jax.checkpoint`` around each block of online metrics, for
    memory) changes nothing but memory."""
    config, spec, _ = problem
    s = config.settings
    ck = Tuner(dataclasses.replace(spec, checkpoint=True), config.params, config.scenario, s)
    draws = draw_set(spec, "train", config.params, config.scenario, s.t_end)
    batch = jax.tree.map(lambda a: a[:4], draws)
    norm = dict(ise0=1e-3, effort0=50.0)
    z = jnp.asarray(spec.gains.inverse(config.params)) + 0.1
    v0, g0, _ = tuner._grad_step(z, batch, norm)
    v1, g1, _ = ck._grad_step(z, batch, norm)
    # two programs: an objective of one-signed integrals, as in the metrics test above, and
    # its gradient (rounding.derivative_atol)
    rtol = 2 * rounding_rtol(s) + s.n_steps * np.finfo(float).eps
    np.testing.assert_allclose(float(v1), float(v0), rtol=rtol)
    g0 = np.asarray(g0)
    np.testing.assert_allclose(np.asarray(g1), g0, rtol=0, atol=derivative_atol(g0, s))


@pytest.mark.slow
def test_a_diverging_scenario_is_reported_not_averaged(problem, tuner):
    config, spec, _ = problem
    s = config.settings
    draws = draw_set(spec, "train", config.params, config.scenario, s.t_end)
    batch = jax.tree.map(lambda a: a[:4], draws)
    broken = dataclasses.replace(batch, scenario=dataclasses.replace(
        batch.scenario, f0=batch.scenario.f0.at[1].set(jnp.nan)))  # fmt: skip
    norm = dict(ise0=1e-3, effort0=50.0)
    z = jnp.asarray(spec.gains.inverse(config.params))
    value, g, bad = tuner._grad_step(z, broken, norm)
    assert np.asarray(bad).tolist() == [False, True, False, False]
    keep = jax.tree.map(lambda a: a[jnp.asarray([0, 2, 3])], batch)
    v3, g3, _ = tuner._grad_step(z, keep, norm)
    assert np.isfinite(float(value)) and np.all(np.isfinite(np.asarray(g)))
    # two programs (another batch): as in test_checkpointed_blocks_give_the_same_gradient
    rtol = 2 * rounding_rtol(s) + s.n_steps * np.finfo(float).eps
    np.testing.assert_allclose(float(value), float(v3), rtol=rtol)
    g3 = np.asarray(g3)
    np.testing.assert_allclose(np.asarray(g), g3, rtol=0, atol=derivative_atol(g3, s))
    # an evaluation whose every scenario diverged has no objective (not 0: it must never win)
    fake = {k: np.ones(3) for k in ("ise", "ise_u_dot", "voltage_excess", "soft_max_ratio")}
    c, n_bad = tuner.cost(dict(fake, finite=np.zeros(3, bool)), norm)
    assert math.isnan(c) and n_bad == 3
    c, n_bad = tuner.cost(dict(fake, finite=np.asarray([True, False, True])), norm)
    assert np.isfinite(c) and n_bad == 1


@pytest.mark.slow
def test_tuning_lowers_the_objective_and_random_search_uses_the_same_box(problem, tuner):
    config, spec, _ = problem
    s = config.settings
    res = tune(spec, config.params, config.scenario, s, progress=False, tuner=tuner)
    h = res.history
    assert (
        len(h["train"]) == spec.iterations and h["simulations"][-1] == spec.iterations * spec.batch
    )
    assert h["validation_iteration"] == [0, 2, 4, 6]
    # the returned gains are the best validation ones: never worse than the start there
    assert res.metrics["validation"]["after"]["objective"] <= h["validation"][0] + 1e-12
    assert res.metrics["train"]["after"]["objective"] < res.metrics["train"]["before"]["objective"]
    assert_feasible(res.params_tuned, spec.gains.e0_max)
    rs = random_search(spec, config.params, config.scenario, s, 5, seed=1, tuner=tuner, block=5)
    assert rs["simulations"].tolist() == [8, 16, 24, 32, 40]
    assert np.all(np.diff(rs["best_so_far"]) <= 0) and rs["best_cost"] == rs["best_so_far"][-1]
    # a candidate re-evaluated independently has the cost random search recorded
    train = draw_set(spec, "train", config.params, config.scenario, s.t_end)
    norm = normalisers(tuner.evaluate(spec.gains.inverse(config.params), train))
    c = tuner.cost(tuner.evaluate(rs["best_z"], train), norm)[0]
    # two programs: as in test_checkpointed_blocks_give_the_same_gradient
    rtol = 2 * rounding_rtol(s) + s.n_steps * np.finfo(float).eps
    assert c == pytest.approx(rs["best_cost"], rel=rtol)


def test_sliding_mode_sign_is_smoothed_only_while_training():
    config, spec, _ = parse_tune_config(tomllib.loads(tune_text("smc_ff")))
    from piezojax.studies.objective import training_params

    assert float(config.params.controller.sign_eps) == 0.0
    assert float(training_params(config.params, spec.objective).controller.sign_eps) == 0.01
    blf = parse_tune_config(tomllib.loads(tune_text()))[0].params
    assert training_params(blf, Objective()) is blf


def test_tuned_config_replaces_K3_by_the_observer_it_tuned(problem):
    config, spec, _ = problem
    raw = tomllib.loads(tune_text())
    p = spec.gains(config.params, jnp.full(spec.gains.dim, 0.3))
    gains = {n: float(getattr(p.observer if n in ("theta", "l_o", "k_o") else p.controller, n))
             for n in spec.gains.names}  # fmt: skip
    out = tuned_config(raw, p, gains)
    assert "tune" not in out and "K3" not in out["observer"]
    assert out["observer"]["k_o"] == gains["k_o"] and out["controller"]["M2"] == gains["M2"]


@pytest.mark.slow
def test_cli_tune_writes_a_config_simulate_runs(tmp_path, capsys):
    cfg = tmp_path / "tune.toml"
    cfg.write_text(tune_text("pi_ff"))
    out = tmp_path / "out"
    assert main(["tune", str(cfg), "--out", str(out), "--no-progress"]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"tuned.toml", "tune.json", "config.toml", "learning_curve.png",
            "test_distributions.png", "trajectory.png"} <= names  # fmt: skip
    tuned = load_config(out / "tuned.toml")
    assert tuned.params.controller.kind == "pi_ff"
    import json

    rep = json.loads((out / "tune.json").read_text())
    assert set(rep["metrics"]) == {"train", "validation", "test"}
    assert rep["gains"]["tuned"]["k_p"] == pytest.approx(float(tuned.params.controller.k_p))
    assert len(rep["history"]["train"]) == 6
    assert main(["simulate", str(out / "tuned.toml"), "--out", str(tmp_path / "sim")]) == 0
    capsys.readouterr()
    # an existing directory is refused without --force; a bad key is one line, exit 2
    assert main(["tune", str(cfg), "--out", str(out), "--no-progress"]) == 2
    assert "--force" in capsys.readouterr().err
    cfg.write_text(tune_text().replace("iterations = 6", "iterations = 6\nsteps = 3"))
    assert main(["tune", str(cfg), "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err.strip()
    assert "tune.steps" in err and len(err.splitlines()) == 1


def test_seeds_budgets_and_sizes_that_cannot_run_are_refused():
    def message(text):
        with pytest.raises(ConfigError) as err:
            parse_tune_config(tomllib.loads(text))
        return str(err.value)

    rs = "\n[tune.random_search]\n"
    assert message(tune_text(extra=rs + "seeds = [0, -1]\n")) == (
        "'tune.random_search.seeds' must be an integer >= 0, got -1"
    )
    assert message(tune_text(extra=rs + "budget_factor = 0\n")) == (
        "'tune.random_search.budget_factor' must be > 0, got 0"
    )
    assert message(tune_text().replace("seed = 3", "seed = -1")) == (
        "'tune.seed' must be an integer >= 0, got -1"
    )
    assert message(tune_text().replace("train = 8", "train = 0")) == (
        "'tune.sets.train' must be an integer >= 1, got 0"
    )
    # sizes: refused while parsing, before a scenario is drawn or a step is compiled
    msg = message(tune_text().replace("train = 8", "train = 1000000000000"))
    assert msg.startswith("'tune.sets.train' = 1000000000000") and "of memory" in msg, msg
    msg = message(tune_text().replace("iterations = 6", "iterations = 1000000000000"))
    assert msg.startswith("'tune.iterations' = 1000000000000") and "use fewer iterations" in msg


@pytest.mark.slow
def test_a_long_tuning_run_says_how_long(problem, tuner):
    config, spec, _ = problem
    short = dataclasses.replace(spec, iterations=3)
    with pytest.warns(UserWarning, match=r"tuning for 3 iterations will take about .* more at "):
        tune(short, config.params, config.scenario, config.settings, progress=False,
             tuner=tuner, long_run_s=0.0)  # fmt: skip
