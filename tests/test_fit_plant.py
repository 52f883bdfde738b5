"""A fit is a plant (``identify.plant``, ``[plant] fit`` / ``[model] fit``, SPEC §1, §7): a force
fit's six combinations come back from the plant whatever the gauges, and with the original
gauges the loop is the original one; a displacement-family fit in contact with an object is,
in free motion, the fitted model itself; relative paths start from the configuration's folder;
the outputs record the fit's path and sha256; every bad input is one line.

The force fit.json is written once per module by the real ``piezojax fit`` on a synthetic
record of set 1, its six combinations held at set 1's (so that the plant must be set 1 to
rounding) and f0 fitted. The displacement-family fit.json files are that file's layout with
another model's parameters, written by the writer the fit command uses (``io.write_json``)."""

import contextlib
import hashlib
import io
import json
import pathlib
import tomllib

import jax.numpy as jnp
import numpy as np
import pytest
from rounding import rounding_atol

from piezojax import cli
from piezojax.config.common import ConfigError
from piezojax.config.simulation import load_config, parse_config
from piezojax.config.tune import tuned_config
from piezojax.identify.loop_form import displacement_from_physical
from piezojax.identify.model import Model
from piezojax.identify.models import FORCE, MODELS, force_combinations
from piezojax.identify.plant import (
    DISPLACEMENT_MODELS,
    plant_from_fit,
    read_fit,
)
from piezojax.identify.records import Record
from piezojax.identify.simulate import predict
from piezojax.io import write_csv, write_json
from piezojax.models.params import PHYSICAL_NAMES, PlantParams, force_coefficients, parameter_set
from piezojax.models.plant import hysteresis_rate
from piezojax.sim.run import simulate

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.toml"
EPS = np.finfo(float).eps
#: Set 1's object and compliance (Table I): what a displacement fit is put in contact with.
OBJECT = dict(p=1.3, c_ob=1.0, k_ob=1 / 3.738)


def run_cli(*argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def force_fit(tmp_path_factory) -> pathlib.Path:
    """``fitdir/fit.json`` of a real ``piezojax fit``: 0.4 s of a 30 V, 5 Hz sine on set 1's
    force model (h(0) = 0.5 µm, f(0) = 0.2 mN), every parameter fixed at set 1's but f0."""
    tmp = tmp_path_factory.mktemp("force_fit")
    c = force_coefficients(parameter_set(1))
    p = dict(force_combinations(c), delta=0.0, f0=0.2, h0=float(c.a5) * 0.5)
    t = np.arange(400) * 1e-3
    u = 30.0 * np.sin(2 * np.pi * 5 * t)
    y = predict(FORCE, p, Record(t, u, u))
    write_csv(tmp / "record.csv", dict(time_s=t, voltage_V=u, force_mN=y))
    fixed = "".join(f"{k} = {{ value = {v!r}, fixed = true }}\n" for k, v in p.items() if k != "f0")
    (tmp / "fit.toml").write_text(
        "[model]\nname = 'force'\n[data]\nfile = 'record.csv'\n[params]\n" + fixed
        + "f0 = { value = 0.0, scale = 1.0 }\n[optimizer]\nwarm_start_steps = 0\nstarts = 1\n"
        "max_iterations = 20\nprogress = false\n"
    )  # fmt: skip
    rc, _, err = run_cli("fit", tmp / "fit.toml", "--out", tmp / "fitdir")
    assert rc == 0, err
    return tmp / "fitdir" / "fit.json"


def sim_config(tmp: pathlib.Path, plant: str, *, name="sim.toml", model="") -> pathlib.Path:
    """configs/paper.toml with ``[plant]`` replaced by the lines ``plant`` (and a ``[model]``
    section of the lines ``model``), 0.2 s in the sampled mode with Euler steps."""
    text = PAPER.read_text().replace("set = 1              # supplementary Table I, nominal set",
                                     plant)  # fmt: skip
    text = text.replace("t_end = 10.0", "t_end = 0.2").replace('mode = "paper"', 'mode = "sampled"')
    text = text.replace('method = "dopri5"', 'method = "euler"')
    if model:
        text = text.replace("[observer]", f"[model]\n{model}\n\n[observer]")
    path = tmp / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def write_fit(path: pathlib.Path, template: pathlib.Path, model: str, params: dict, **keys):
    """A fit.json of ``model`` with ``params``: the layout of the real ``template``, written by
    the fit command's writer."""
    summary = json.loads(template.read_text())
    summary.update(model=model, params=params, **keys)
    summary["settings"]["model"] = model
    write_json(path, summary)
    return path


# --------------------------------------------------------------------------------------------
# Force fits


GAUGES = [dict(d_p=1.0773), dict(alpha1=2.0, c_ob=0.5, d_p=3.5)]


@pytest.mark.parametrize("gauges", GAUGES, ids=["table_I", "other"])
def test_force_fit_plant_reproduces_the_six_combinations(force_fit, gauges):
    """force_coefficients of the plant give back a1, a2, a3, A a5, B, Gamma of fit.json whatever
    the gauges (a chain of about six roundings: 16 ulps), and a2 a5 = a3 a4 holds (SPEC §7)."""
    fit = read_fit(force_fit)
    P = plant_from_fit(fit, gauges)
    c = force_coefficients(P)
    got = dict(a1=c.a1, a2=c.a2, a3=c.a3, Ahat=c.A * c.a5, B=c.B, Gammahat=c.Gamma)
    for k, v in got.items():
        assert float(v) == pytest.approx(fit.params[k], rel=16 * EPS, abs=0), k
    assert float(c.a2 * c.a5) == pytest.approx(float(c.a3 * c.a4), rel=16 * EPS)
    for k in ("alpha1", "c_ob", "d_p"):  # the gauges are the plant's, as given
        assert float(getattr(P, k)) == {"alpha1": 1.0, "c_ob": 1.0, **gauges}[k]


def test_force_fit_plant_is_the_original_plant_and_loop(tmp_path, force_fit):
    """With Table I's gauges the plant is set 1 (to rounding) and its closed loop is set 1's."""
    fitted = load_config(sim_config(tmp_path, f'fit = "{force_fit}"\nd_p = 1.0773'))
    nominal = load_config(sim_config(tmp_path, "set = 1", name="nominal.toml"))
    P, Q = fitted.params.plant, nominal.params.plant
    assert type(P) is PlantParams and fitted.params.model is P  # the model stays the plant
    for k in PHYSICAL_NAMES:
        assert float(getattr(P, k)) == pytest.approx(float(getattr(Q, k)), rel=32 * EPS), k
    s = fitted.settings
    a = simulate(nominal.params, nominal.scenario, s)
    b = simulate(fitted.params, fitted.scenario, s)
    for k in ("f", "h", "u", "f_hat", "h_hat", "delta_hat"):
        # the same loop on parameters that differ by rounding (rounding.rounding_atol)
        np.testing.assert_allclose(np.asarray(b[k]), np.asarray(a[k]), rtol=0,
                                   atol=rounding_atol(a[k], s, ulps=32), err_msg=k)  # fmt: skip


def test_relative_fit_paths_start_from_the_config_folder(tmp_path, force_fit, monkeypatch):
    """A relative ``fit`` resolves against the configuration file's folder, not the current
    directory (``load_config``, and ``parse_config(raw, base)``); ``[model] fit`` likewise."""
    rel = (pathlib.Path("..") / force_fit.parent.name / "fit.json").as_posix()
    cfg_path = sim_config(force_fit.parent.parent / "deep", "set = 1",
                          model=f'fit = "{rel}"\nd_p = 1.0773')  # fmt: skip
    monkeypatch.chdir(tmp_path)  # elsewhere: the path must not depend on it
    cfg = load_config(cfg_path)
    assert cfg.fits["model"]["path"] == str(force_fit.resolve())
    assert "plant" not in cfg.fits and cfg.params.model is not cfg.params.plant
    raw = tomllib.loads(cfg_path.read_text())
    assert parse_config(raw, cfg_path.parent).fits == cfg.fits
    with pytest.raises(ConfigError, match="fit file not found"):
        parse_config(raw)  # from the current directory, where it is not
    # tuned.toml lives in another folder: tuned_config writes the path absolute
    out = tuned_config(raw, cfg.params, {}, cfg_path.parent)
    assert out["model"]["fit"] == str(force_fit.resolve())
    assert parse_config(out).fits == cfg.fits


def test_cli_simulate_records_the_fit_path_and_sha256(tmp_path, force_fit):
    """metrics.json's run block names the fit file by resolved path and sha256 of its bytes."""
    cfg = sim_config(tmp_path, f'fit = "{force_fit}"\nd_p = 1.0773').read_text()
    (tmp_path / "short.toml").write_text(cfg.replace("t_end = 0.2", "t_end = 0.05"))
    rc, _, err = run_cli("simulate", tmp_path / "short.toml", "--out", tmp_path / "out")
    assert rc == 0, err
    fits = json.loads((tmp_path / "out" / "metrics.json").read_text())["run"]["fits"]
    assert fits["plant"]["sha256"] == hashlib.sha256(force_fit.read_bytes()).hexdigest()
    assert fits["plant"]["path"] == str(force_fit.resolve())
    assert fits["plant"]["gauges"] == dict(alpha1=1.0, c_ob=1.0, d_p=1.0773)
    assert fits["plant"]["model"] == "force" and "model" not in fits


# --------------------------------------------------------------------------------------------
# Displacement-family fits

H0 = 0.7  # the loop's initial hysteresis [µm]: q(0) = -h(0) at u = 0
_CLASSICAL = displacement_from_physical(alpha2=2e-3, d_p=1.0773, A=0.40648, B=0.02,
                                        Gamma=0.00833, h0=H0)  # fmt: skip
#: Each displacement model with known parameters (alpha1 = 1.25 where the plant rescales it).
DISPLACEMENT_FITS = {
    "displacement": dict(_CLASSICAL),
    "displacement_gbw": dict(_CLASSICAL, n=1.3),
    "displacement_asym": dict(_CLASSICAL, k2=2e-3),
    "displacement_creep": dict(_CLASSICAL, alpha1=1.25, kc=0.05, tau_c=0.3, c0=0.0),
    "displacement_2pole": dict(_CLASSICAL, alpha1=1.25, tau2=3e-3, q0=-H0 * 1.25, rho10=-H0),
    "prandtl_ishlinskii": dict(
        alpha1=1.0,
        alpha2=2e-3,
        w0=0.3,
        r_max=60.0,
        eps=0.5,
        u_turn=0.0,
        u_start=0.0,
        offset=0.0,
        rho0=0.0,
        **{f"w{i}": 0.05 / i for i in range(1, 12)},
    ),  # fmt: skip
}


def _full(name: str) -> dict:
    p = {s.name: s.value for s in MODELS[name].defaults}
    p.update(DISPLACEMENT_FITS[name])
    return p


def displacement_config(tmp: pathlib.Path, name: str, h0: float, model: str | None = None,
                        plant: str = "") -> pathlib.Path:  # fmt: skip
    """A simulate config with ``[plant] fit = "fit.json"`` in contact with set 1's object,
    ``[initial] h = h0`` and ``[model]`` set 1 (none for the classical ``displacement``)."""
    if model is None:
        model = "" if name == "displacement" else "set = 1"
    obj = f'fit = "fit.json"\np = {OBJECT["p"]}\nc_ob = 1.0\nk_ob = {OBJECT["k_ob"]!r}'
    path = sim_config(tmp, plant or obj, model=model)
    path.write_text(path.read_text().replace("h = 2.0", f"h = {h0!r}"))
    return path


def free_motion(P, h0: float) -> Model:
    """The plant's actuator in free motion (F = 0), written with the plant's own laws (those the
    loop calls: ``plant.hysteresis_rate``, a drive plant's ``rates``): $\\tau \\rho' +
    \\alpha_1 \\rho = Y$, $Y = d_p u + d_2 u^2 - h$; output ρ."""
    c = force_coefficients(P)
    drive = hasattr(c, "rates")
    tau = P.tau2 if hasattr(P, "tau2") else P.alpha2
    d2 = getattr(c, "d2", 0.0)

    def field(p, x, w):
        u, du = w
        rho, h = x[0], x[1]
        if drive:
            h_rate, x_rate = c.rates(x[2], u, du)
            return ((c.d_p * u - h - P.alpha1 * rho) / tau, h_rate, x_rate)
        return ((P.d_p * u + d2 * u * u - h - P.alpha1 * rho) / tau, hysteresis_rate(c, h, du))

    x0 = (jnp.asarray(0.0), jnp.asarray(h0)) + ((c.internal_state(),) if drive else ())
    return Model(name="free_motion", param_names=(), initial_names=(), state_names=(),
                 vector_field=field, initial_state=lambda p: x0, output=lambda p, x: x[0],
                 input_name="voltage", output_name="displacement", input_unit="V",
                 output_unit="um", input_sampling="linear", defaults=(), gauge="")  # fmt: skip


@pytest.mark.parametrize("name", list(DISPLACEMENT_FITS))
def test_displacement_fit_plant_in_free_motion_is_the_fitted_model(tmp_path, force_fit, name):
    """The plant of a displacement fit, driven by a voltage without the object, gives the fitted
    model's displacement (its own free run on the same input, same RK4 steps): the two are the
    same equations arranged otherwise, so they agree to rounding (rounding.rounding_atol)."""
    assert name in DISPLACEMENT_MODELS
    write_fit(tmp_path / "fit.json", force_fit, name, _full(name))
    h0 = 0.0 if name == "prandtl_ishlinskii" else H0  # virgin plays: no hysteresis state
    cfg = load_config(displacement_config(tmp_path, name, h0))
    P = cfg.params.plant
    assert type(P).__name__ == DISPLACEMENT_MODELS[name]
    t = np.arange(400) * 1e-3
    u = 40.0 * np.sin(2 * np.pi * 5 * t) + 10.0 * np.sin(2 * np.pi * 13 * t)
    rec = Record(t, u, u)
    y_fit = predict(MODELS[name], _full(name), rec)
    y_plant = predict(free_motion(P, h0), {}, rec)
    assert np.ptp(y_fit) > 10.0  # tens of µm: the hysteresis is exercised
    np.testing.assert_allclose(y_plant, y_fit, rtol=0,
                               atol=rounding_atol(y_fit, steps=t.size, stages=4))  # fmt: skip
    # the closed loop runs on it (the model: the plant itself, or set 1 where the plant has
    # internal states or a law the observer does not assume)
    traj = simulate(cfg.params, cfg.scenario, cfg.settings)
    assert np.all(np.isfinite(np.asarray(traj["f"])))
    assert float(traj["h"][0]) == h0


# --------------------------------------------------------------------------------------------
# Bad input: one line naming the file, the model or the key


def refused(path: pathlib.Path, *needles: str) -> str:
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    for needle in needles:
        assert needle in msg, f"{needle!r} not in {msg!r}"
    assert "\n" not in msg
    return msg


FORCE_PLANT = 'fit = "fit.json"\nd_p = 1.0773'


@pytest.mark.parametrize("text, needles", [
    ("not json {", ("not a fit.json", "not valid JSON")),
    ('{"rmse": 1.0}', ("not a fit.json written by `piezojax fit`", "'model'", "'params'")),
    ("[1, 2]", ("not a fit.json", "a JSON list")),
])  # fmt: skip
def test_a_file_that_is_not_a_fit_json(tmp_path, text, needles):
    (tmp_path / "fit.json").write_text(text)
    refused(sim_config(tmp_path, FORCE_PLANT), "'plant.fit'", str(tmp_path / "fit.json"), *needles)


def test_a_fit_that_did_not_converge_or_lacks_parameters(tmp_path, force_fit):
    summary = json.loads(force_fit.read_text())
    cfg = sim_config(tmp_path, FORCE_PLANT)
    (tmp_path / "fit.json").write_text(json.dumps(dict(summary, converged=False,
                                                       message="max_iterations reached")))  # fmt: skip
    refused(cfg, "fit.json", "did not converge", "max_iterations reached", "refit")
    params = {k: v for k, v in summary["params"].items() if k != "a3"}
    (tmp_path / "fit.json").write_text(json.dumps(dict(summary, params=params)))
    refused(cfg, "fit.json", "params lack a3")
    (tmp_path / "fit.json").write_text(json.dumps(dict(summary, model="spline")))
    refused(cfg, "fit.json", "model 'spline' is not a model piezojax fits")
    refused(sim_config(tmp_path, 'fit = "nowhere.json"\nd_p = 1.0'), "fit file not found",
            str(tmp_path / "nowhere.json"))  # fmt: skip
    refused(sim_config(tmp_path, "fit = 3"), "'plant.fit' must be the path of a fit.json")


@pytest.mark.parametrize("model", ["oscillator", "sparse_regression"])
def test_a_model_that_cannot_be_a_plant_is_named(tmp_path, force_fit, model):
    params = {s.name: s.value for s in MODELS[model].defaults}
    write_fit(tmp_path / "fit.json", force_fit, model, params)
    refused(sim_config(tmp_path, FORCE_PLANT), f"model '{model}' cannot be a plant",
            str(tmp_path / "fit.json"))  # fmt: skip


def test_missing_gauges_are_named_with_the_reason(tmp_path, force_fit):
    write_fit(
        tmp_path / "fit.json", force_fit, "force", json.loads(force_fit.read_text())["params"]
    )
    refused(sim_config(tmp_path, 'fit = "fit.json"'), "missing key 'plant.d_p'", "six combinations",
            "SPEC §7")  # fmt: skip
    refused(sim_config(tmp_path, "set = 1", model='fit = "fit.json"'), "missing key 'model.d_p'")
    write_fit(tmp_path / "fit.json", force_fit, "displacement", _full("displacement"))
    for key, why in (("p", "compliance"), ("c_ob", "damping"), ("k_ob", "stiffness")):
        rest = "".join(f"{k} = 1.0\n" for k in ("p", "c_ob", "k_ob") if k != key)
        refused(sim_config(tmp_path, f'fit = "fit.json"\n{rest}'), f"missing key 'plant.{key}'",
                "free-motion displacement fit", why)  # fmt: skip


def test_other_keys_beside_a_fit_are_refused(tmp_path, force_fit):
    write_fit(
        tmp_path / "fit.json", force_fit, "force", json.loads(force_fit.read_text())["params"]
    )
    refused(sim_config(tmp_path, FORCE_PLANT + "\nA = 0.3"), "unknown key 'plant.A'",
            "fit, alpha1, c_ob, d_p")  # fmt: skip
    refused(sim_config(tmp_path, FORCE_PLANT + "\nset = 1"), "either 'plant.fit' or 'plant.set'")
    refused(sim_config(tmp_path, 'fit = "fit.json"\nd_p = 0.0'), "'plant.d_p' must be > 0")
    # gauges for which the combinations give no physical plant: alpha2 < 0
    refused(sim_config(tmp_path, 'fit = "fit.json"\nd_p = 5.0'), "plant.alpha2 must be > 0",
            "d_p = 5", "change those values")  # fmt: skip
    write_fit(tmp_path / "fit.json", force_fit, "displacement", dict(_full("displacement"), B=0.0))
    refused(displacement_config(tmp_path, "displacement", 0.0), "no finite d_p, A",
            "quadratic-hysteresis limit")  # fmt: skip


def test_a_plant_the_observer_cannot_assume_needs_a_model(tmp_path, force_fit):
    """A drive or generalized plant is no model for the observer and controller: without
    [model] (or with [model] fit = such a fit) the error says what to give (as a plant, sweeps,
    tuning and attacks take it: tests/test_fit_plant_studies.py)."""
    write_fit(tmp_path / "fit.json", force_fit, "displacement_creep", _full("displacement_creep"))
    refused(displacement_config(tmp_path, "displacement_creep", 0.0, model=""),
            "without a [model] section", "CreepPlantParams", "'displacement_creep'",
            "classical Bouc-Wen")  # fmt: skip
    obj = "".join(f"{k} = {v!r}\n" for k, v in OBJECT.items())
    refused(sim_config(tmp_path, "set = 1", model=f'fit = "fit.json"\n{obj}'), "'model.fit'",
            "CreepPlantParams")  # fmt: skip
    refused(displacement_config(tmp_path, "displacement_creep", 0.0, model="A = 0.3"),
            "[model] without 'set' or 'fit'", "CreepPlantParams")  # fmt: skip


def test_cli_prints_one_line_and_exits_nonzero(tmp_path, force_fit):
    write_fit(tmp_path / "fit.json", force_fit, "oscillator",
              {s.name: s.value for s in MODELS["oscillator"].defaults})  # fmt: skip
    cfg = sim_config(tmp_path, FORCE_PLANT)
    text = cfg.read_text()
    for command, extra in (("simulate", ""), ("sweep", "\n[sweep]\ndraws = 1\n"),
                           ("tune", "\n[tune]\n"), ("attack", "\n[attack]\n")):  # fmt: skip
        cfg.write_text(text + extra)
        rc, _, err = run_cli(command, cfg, "--out", tmp_path / "out")
        lines = err.strip().splitlines()
        assert rc == 2 and len(lines) == 1 and "Traceback" not in err, (command, err)
        assert lines[0].startswith("piezojax: error: ") and "model 'oscillator'" in lines[0]
        assert str(tmp_path / "fit.json") in lines[0]
