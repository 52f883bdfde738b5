"""A fit is a plant in sweeps, tuning and attacks (issue 21 §1, ``studies.fit_plants``): with no
plant uncertainty the draws keep the fitted plant as it is; with ``uncertainty = r`` they
perturb the plant's own parameters (each element by 1 + r U(-1, 1), reproducibly from
(seed, index)); unknown names, Table I sets and ``model_follows_set`` are one-line errors; a
sweep, a tuning run and an attack run on a generalized Bouc-Wen and a Prandtl–Ishlinskii plant.

The fit.json files are written by ``test_fit_plant``'s writer with that module's parameters of
each model; their template is the least that ``identify.plant.read_fit`` reads (model, params,
converged, settings), not a real fit (which the fit-plant tests run once already)."""

import json
import pathlib
import tomllib

import jax
import numpy as np
import pytest
from test_fit_plant import OBJECT, _full, run_cli, sim_config, write_fit

from piezojax.config.attack import parse_attack_config
from piezojax.config.common import ConfigError
from piezojax.config.simulation import parse_config
from piezojax.config.sweep import parse_sweep_config
from piezojax.config.tune import parse_tune_config, tuned_config
from piezojax.models.drive_plants import PIPlantParams
from piezojax.models.params import GeneralizedPlantParams
from piezojax.studies.attack import gradient_attack, random_search
from piezojax.studies.fit_plants import (
    STATE_FIELDS,
    FittedPlantUncertainty,
    plant_parameters,
)
from piezojax.studies.scenarios import (
    PlantUncertainty,
    ScenarioDistribution,
    draw_batch,
    index_draw,
)
from piezojax.studies.sweep import run_sweep
from piezojax.studies.tune import draw_set

EPS = np.finfo(float).eps
MODELS = {"displacement_gbw": GeneralizedPlantParams, "prandtl_ishlinskii": PIPlantParams}


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> pathlib.Path:
    path = tmp_path_factory.mktemp("template") / "fit.json"
    path.write_text(json.dumps(dict(model="force", params={}, converged=True, settings={})))
    return path


def fit_raw(tmp: pathlib.Path, template, name: str, **sections) -> dict:
    """configs/paper.toml on the fitted ``name`` plant in contact with set 1's object, model set
    1, 0.2 s sampled with Euler steps (``test_fit_plant.sim_config``), plus ``sections``."""
    write_fit(tmp / "fit.json", template, name, _full(name))
    obj = "".join(f"{k} = {v!r}\n" for k, v in OBJECT.items())
    raw = tomllib.loads(sim_config(tmp, f'fit = "fit.json"\n{obj}', model="set = 1").read_text())
    return dict(raw, **sections)


def sweep_of(tmp, template, name, scenarios, draws=4, **sweep):
    raw = fit_raw(
        tmp, template, name, sweep=dict(seed=3, draws=draws, scenarios=scenarios, **sweep)
    )
    return parse_sweep_config(raw, tmp)


def leaves(P) -> dict[str, np.ndarray]:
    return {f: np.asarray(getattr(P, f)) for f in P.__dataclass_fields__}


SCENARIOS = dict(initial_error=0.5, disturbance=dict(family="paper", gain=[0.5, 2.0]))


@pytest.mark.parametrize("name", list(MODELS))
def test_without_uncertainty_the_draws_keep_the_fitted_plant(tmp_path, template, name):
    """uncertainty = 0 (the default): every drawn plant is the fitted one, leaf for leaf and bit
    for bit, while the disturbance and the initial error are drawn."""
    cfg, spec = sweep_of(tmp_path, template, name, SCENARIOS)
    P = cfg.params.plant
    assert type(P) is MODELS[name] and spec.distribution.plant.relative == 0.0
    d = draw_batch(3, np.arange(5), spec.distribution, cfg.params, cfg.scenario, 0.2)
    assert type(d.params.plant) is type(P) and d.params.model is not None
    for k, v in leaves(P).items():
        got = np.asarray(getattr(d.params.plant, k))
        assert np.array_equal(got, np.broadcast_to(v, got.shape)), k
    assert np.unique(np.asarray(d.scenario.disturbance.gain)).size == 5
    assert np.unique(np.asarray(d.scenario.f0)).size == 5


def _ratios(drawn, P, names):
    """drawn / nominal of every element of the parameters ``names`` (nominal ≠ 0 only)."""
    out = []
    for n in names:
        x = np.asarray(getattr(drawn, n))
        x0 = np.broadcast_to(np.asarray(getattr(P, n)), x.shape)
        out.append((x / np.where(x0 == 0, 1.0, x0))[x0 != 0])
    return np.concatenate(out)


@pytest.mark.parametrize("name, names", [
    ("displacement_gbw", None),                        # default: every parameter of the plant
    ("prandtl_ishlinskii", ["weights", "eps", "p"]),   # a vector parameter, element by element
])  # fmt: skip
def test_uncertainty_perturbs_the_plant_own_parameters(tmp_path, template, name, names):
    """uncertainty = r: each element of each named parameter is its nominal times a factor in
    [1 - r, 1 + r] (roundings of the factor, the product and the ratio: 4 ulps), the others are the nominal exactly,
    the factors differ between elements and draws, and scenario i of a seed is the same
    whatever batch it is drawn in; another seed draws another plant."""
    r = 0.2
    plant_t = dict(uncertainty=r, **({} if names is None else dict(names=names)))
    cfg, spec = sweep_of(tmp_path, template, name, dict(SCENARIOS, plant=plant_t))
    P, unc = cfg.params.plant, spec.distribution.plant
    have = plant_parameters(P)
    assert isinstance(unc, FittedPlantUncertainty) and unc.parameters == have
    assert unc.names == (have if names is None else tuple(names))
    assert not set(STATE_FIELDS) & set(have)
    dist, base, sc = spec.distribution, cfg.params, cfg.scenario
    d = draw_batch(3, np.arange(6), dist, base, sc, 0.2)
    ratio = _ratios(d.params.plant, P, unc.names)
    assert ratio.size >= 6 * (len(unc.names) - 1)  # every draw (gbw's d2 = 0 has no ratio)
    assert np.all(ratio >= (1 - r) * (1 - 4 * EPS)) and np.all(ratio <= (1 + r) * (1 + 4 * EPS))
    assert np.unique(ratio).size == ratio.size  # one factor per element and draw
    assert np.ptp(ratio) > r  # they spread over the range
    for k, v in leaves(P).items():
        if k not in unc.names:
            got = np.asarray(getattr(d.params.plant, k))
            assert np.array_equal(got, np.broadcast_to(v, got.shape)), k
    one = index_draw(draw_batch(3, np.array([4]), dist, base, sc, 0.2), 0)
    for k in unc.names:
        assert np.array_equal(np.asarray(getattr(one.params.plant, k)),
                              np.asarray(getattr(d.params.plant, k))[4]), k  # fmt: skip
    other = draw_batch(4, np.arange(6), dist, base, sc, 0.2)
    assert not np.array_equal(np.asarray(getattr(other.params.plant, unc.names[0])),
                              np.asarray(getattr(d.params.plant, unc.names[0])))  # fmt: skip


def test_a_parameter_factor_does_not_depend_on_the_other_names(tmp_path, template):
    """The variates cover all of the plant's parameters in their order, so that ``p`` draws the
    same factor whether it is perturbed alone or with every other parameter; the Python API's
    default ``PlantUncertainty(r)`` stands for every parameter of the plant, and its names (of
    the classical plant) that the plant has are the plant's."""
    cfg, _ = sweep_of(tmp_path, template, "prandtl_ishlinskii", {})
    P = cfg.params.plant
    p = []
    for unc in (PlantUncertainty(0.3), PlantUncertainty(0.3, names=("p",)),
                FittedPlantUncertainty.create(P, 0.3, ["p"])):  # fmt: skip
        d = draw_batch(0, np.arange(3), ScenarioDistribution(plant=unc), cfg.params,
                       cfg.scenario, 0.2)  # fmt: skip
        p.append(np.asarray(d.params.plant.p))
        changed = not np.array_equal(np.asarray(d.params.plant.weights[0]), P.weights)
        assert changed == (unc.names == PlantUncertainty().names)
    assert np.array_equal(p[0], p[1]) and np.array_equal(p[1], p[2])
    assert not np.any(p[0] == float(P.p))


def one_line_error(call, *needles) -> str:
    with pytest.raises((ConfigError, ValueError)) as info:
        call()
    msg = str(info.value)
    assert "\n" not in msg, msg
    for n in needles:
        assert n in msg, f"{n!r} not in {msg!r}"
    return msg


def test_unknown_names_sets_and_model_follows_set_are_one_line_errors(tmp_path, template):
    pi = "prandtl_ishlinskii"
    sweep = lambda sc, **kw: lambda: sweep_of(tmp_path, template, pi, sc, **kw)  # noqa: E731
    one_line_error(sweep(dict(plant=dict(uncertainty=0.1, names=["A", "weights", "kc"]))),
                   "sweep.scenarios.plant", "unknown plant parameters ['A', 'kc']",
                   "PIPlantParams", "w0, weights, thresholds, eps")  # fmt: skip
    one_line_error(sweep(dict(plant=dict(sets=[1, 2]))), "sweep.scenarios.plant",
                   "Table I sets of the classical plant", "PIPlantParams", "drop 'sets'")  # fmt: skip
    one_line_error(sweep(dict(plant=dict(model_follows_set=True))), "model_follows_set",
                   "assume the classical Bouc-Wen plant")  # fmt: skip
    one_line_error(sweep({}, axis=[dict(name="plant.set", values=[1, 2])]), "'plant.set'",
                   "Table I set")  # fmt: skip
    one_line_error(sweep({}, axis=[dict(name="plant.weights", values=[1.0])]),
                   "no scalar parameter 'weights'", "alpha1, alpha2, p, c_ob, k_ob, w0, eps")  # fmt: skip
    # tune configs read their scenarios the same way
    raw = fit_raw(tmp_path, template, pi, tune=dict(
        gains=["k1"], iterations=1, scenarios=dict(plant=dict(uncertainty=0.1, names=["B"]))))  # fmt: skip
    one_line_error(lambda: parse_tune_config(raw, tmp_path), "tune.scenarios.plant",
                   "unknown plant parameters ['B']")  # fmt: skip
    # the Python API: a classical plant's names drawn around a plant without them
    cfg, _ = sweep_of(tmp_path, template, pi, {})
    dist = ScenarioDistribution(plant=PlantUncertainty(0.1, names=("A", "B")))
    one_line_error(lambda: draw_batch(0, np.arange(2), dist, cfg.params, cfg.scenario, 0.2),
                   "unknown plant parameters ['A', 'B']", "PIPlantParams")  # fmt: skip
    sets = ScenarioDistribution(plant=PlantUncertainty(0.0, sets=(1,)))
    one_line_error(lambda: draw_batch(0, np.arange(2), sets, cfg.params, cfg.scenario, 0.2),
                   "Table I sets")  # fmt: skip


@pytest.mark.parametrize("name", [
    "displacement_gbw",  # default suite; the Prandtl–Ishlinskii plant: the CLI sweep below
    pytest.param("prandtl_ishlinskii", marks=pytest.mark.slow),
])  # fmt: skip
def test_a_sweep_runs_on_a_fitted_plant(tmp_path, template, name):
    """A small sweep (±10 % on the plant's parameters, 3 draws and a grid axis on one of the
    plant's own scalar parameters, the nominal that the draws perturb) runs, every scenario
    stays finite, and the drawn scalar parameters are columns."""
    axis = dict(name="plant.eps" if name == "prandtl_ishlinskii" else "plant.n", values=[1.0])
    cfg, spec = sweep_of(tmp_path, template, name, dict(plant=dict(uncertainty=0.1)), draws=3,
                         axis=[axis])  # fmt: skip
    res = run_sweep(spec, cfg.params, cfg.scenario, cfg.settings, progress=False)
    cols = res.columns
    assert np.all(np.asarray(cols["finite"])) and cols["max_abs_e"].shape == (3,)
    key = axis["name"]
    assert np.all(np.asarray(cols[f"grid.{key}"]) == 1.0)
    drawn = np.asarray(cols[key])  # the axis' value, then ±10 % (4 ulps as above)
    assert np.all(np.abs(drawn - 1.0) <= 0.1 * (1 + 4 * EPS)) and np.unique(drawn).size == 3
    assert np.unique(np.asarray(cols["plant.p"])).size == 3


def test_cli_sweep_on_a_prandtl_ishlinskii_fit(tmp_path, template):
    """``piezojax sweep`` end to end on a Prandtl–Ishlinskii fit plant: sweep.csv has a row per
    draw with the drawn plant's scalar parameters, summary.json names the fit file."""
    import tomli_w

    raw = fit_raw(tmp_path, template, "prandtl_ishlinskii", sweep=dict(
        draws=2, scenarios=dict(plant=dict(uncertainty=0.2, names=["w0", "eps"]))))  # fmt: skip
    (tmp_path / "sweep.toml").write_text(tomli_w.dumps(raw))
    rc, _, err = run_cli("sweep", tmp_path / "sweep.toml", "--out", tmp_path / "out",
                         "--no-progress", "--no-figures")  # fmt: skip
    assert rc == 0, err
    header = (tmp_path / "out" / "sweep.csv").read_text().splitlines()
    assert len(header) == 3 and "plant.eps" in header[0] and "plant.A" not in header[0]
    fits = json.loads((tmp_path / "out" / "summary.json").read_text())["run"]["fits"]
    assert fits["plant"]["model"] == "prandtl_ishlinskii"


def tune_raw(tmp_path, template, name="displacement_gbw") -> dict:
    return fit_raw(tmp_path, template, name, tune=dict(
        gains=["k1", "k2"], iterations=1, batch=2, eval_every=1,
        sets=dict(train=2, validation=2, test=2), scenarios=dict(plant=dict(uncertainty=0.1))))  # fmt: skip


def test_tune_draws_around_the_fitted_plant_and_keeps_the_fit(tmp_path, template):
    """A tuning config on a Prandtl–Ishlinskii fit plant: its training and test sets draw that
    plant (±10 % on each of its parameters, other sets other draws), and tuned.toml's
    configuration keeps ``[plant] fit`` (absolute) and gives back the same plant."""
    raw = tune_raw(tmp_path, template, "prandtl_ishlinskii")
    cfg, spec, _ = parse_tune_config(raw, tmp_path)
    P = cfg.params.plant
    assert isinstance(spec.distribution.plant, FittedPlantUncertainty)
    train, test = (draw_set(spec, k, cfg.params, cfg.scenario, 0.2) for k in ("train", "test"))
    for d in (train, test):
        assert type(d.params.plant) is PIPlantParams
        assert np.all(np.abs(_ratios(d.params.plant, P, plant_parameters(P)) - 1) <= 0.1 + 4 * EPS)
    assert not np.array_equal(np.asarray(train.params.plant.w0), np.asarray(test.params.plant.w0))
    out = tuned_config(raw, cfg.params, {"k1": 150.0}, tmp_path)
    assert out["plant"] == dict(raw["plant"], fit=str((tmp_path / "fit.json").resolve()))
    again = parse_config(out)
    assert float(again.params.controller.k1) == 150.0
    for k, v in leaves(P).items():
        assert np.array_equal(np.asarray(getattr(again.params.plant, k)), v), k


@pytest.mark.slow
def test_cli_tune_on_a_fitted_plant_keeps_the_fit(tmp_path, template):
    """``piezojax tune`` (one iteration, two scenarios a set, ±10 % on the fitted plant) runs
    on a generalized Bouc-Wen fit plant and writes a tuned.toml whose [plant] is the same fit
    (absolute path) with the same object and compliance."""
    import tomli_w

    raw = tune_raw(tmp_path, template)
    cfg, _, _ = parse_tune_config(raw, tmp_path)
    (tmp_path / "tune.toml").write_text(tomli_w.dumps(raw))
    rc, _, err = run_cli("tune", tmp_path / "tune.toml", "--out", tmp_path / "out",
                         "--no-progress", "--no-figures")  # fmt: skip
    assert rc == 0, err
    tuned = tomllib.loads((tmp_path / "out" / "tuned.toml").read_text())
    assert tuned["plant"] == dict(raw["plant"], fit=str((tmp_path / "fit.json").resolve()))
    again = parse_config(tuned)
    assert type(again.params.plant) is GeneralizedPlantParams
    for k, v in leaves(cfg.params.plant).items():
        assert np.array_equal(np.asarray(getattr(again.params.plant, k)), v), k


def attack_of(tmp_path, template):
    raw = fit_raw(tmp_path, template, "prandtl_ishlinskii", attack=dict(
        starts=2, iterations=1, spacing=0.1, bisection_steps=0, max_doublings=0,
        random_chunk=2))  # fmt: skip
    cfg, spec, _ = parse_attack_config(raw, tmp_path)
    assert type(cfg.params.plant) is PIPlantParams
    return cfg, spec


@pytest.mark.slow
def test_random_search_attack_on_a_fitted_plant(tmp_path, template):
    """An attack config takes a fitted plant (the attack shapes the disturbance; the plant
    stays fixed, so nothing of it is refused): the random search runs on a Prandtl–Ishlinskii
    plant and reports a finite worst ratio."""
    cfg, spec = attack_of(tmp_path, template)
    r = random_search(cfg.params, cfg.scenario, cfg.settings, spec, 1.0, 2)
    assert r["simulations"] == 2 and np.isfinite(r["best_ratio"]) and r["best_ratio"] > 0


@pytest.mark.slow
def test_gradient_attack_on_a_fitted_plant(tmp_path, template):
    """One gradient step from two starts on the Prandtl–Ishlinskii plant runs and reports a
    finite worst ratio."""
    cfg, spec = attack_of(tmp_path, template)
    r = gradient_attack(cfg.params, cfg.scenario, cfg.settings, spec, 1.0,
                        key=jax.random.PRNGKey(0))  # fmt: skip
    assert r["simulations"] == 2 and np.isfinite(r["best_ratio"])
