"""Records and the ``fit``/``predict`` CLI: files written, and one-line errors (exit 2, nothing
written under --out) on every kind of bad input the issue lists."""

import contextlib
import io
import json
import pathlib

import numpy as np
import pytest

from piezojax import cli
from piezojax.identify.model import FitError
from piezojax.identify.models import FORCE, force_combinations
from piezojax.identify.records import Record, check_time_base, load_record
from piezojax.identify.simulate import predict
from piezojax.models.params import force_coefficients, parameter_set

ROOT = pathlib.Path(__file__).resolve().parents[1]
UNITS = dict(time="s", input="V", output="mN")


def run(*argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def write(path, header, rows):
    lines = [",".join(header)] + [",".join(str(v) for v in r) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def force_csv(tmp_path_factory):
    """A synthetic force record (set 1, multisine voltage, h(0) != 0)."""
    t = np.arange(0, 3.0, 2e-3)
    u = 30 * (np.sin(2 * np.pi * 0.7 * t) + np.sin(2 * np.pi * 1.9 * t + 1.0))
    c = force_coefficients(parameter_set(1))
    p = dict(force_combinations(c), delta=0.0, f0=0.2, h0=0.05)
    y = predict(FORCE, p, Record(t, u))
    path = tmp_path_factory.mktemp("data") / "force.csv"
    write(path, ["time_s", "voltage_V", "force_mN"], zip(t, u, y, strict=True))
    return path


def config(tmp_path, *replacements, name="fit.toml"):
    text = (ROOT / "configs" / "fit_force.toml").read_text()
    text = text.replace("warm_start_steps = 100", "warm_start_steps = 20\nprogress = false")
    text = text.replace("starts = 4", "starts = 1")
    for old, new in replacements:
        assert old in text, old
        text = text.replace(old, new)
    p = tmp_path / name
    p.write_text(text)
    return p


def one_error(err, *needles):
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("piezojax: error: "), err
    for n in needles:
        assert n in lines[0], (n, lines[0])


def test_fit_and_predict_round_trip(tmp_path, force_csv):
    out = tmp_path / "fit"
    rc, stdout, err = run("fit", config(tmp_path), "--data", force_csv, "--out", out)
    assert rc == 0, err
    summary = json.loads((out / "fit.json").read_text())
    for key in ("model", "params", "std_errors", "correlation", "rmse", "nrmse", "iterations",
                "wall_time_s", "gauge", "converged", "singular_values"):  # fmt: skip
        assert key in summary, key
    assert summary["model"] == "force" and summary["params"]["delta"] == 0.0
    assert summary["nrmse"] < 1e-6
    for png in ("output.png", "residual.png", "loop.png"):
        assert (out / png).stat().st_size > 1000
    pred = tmp_path / "pred.csv"
    rc, stdout, err = run("predict", out / "fit.json", "--data", force_csv, "--out", pred)
    assert rc == 0, err
    assert "nrmse" in stdout
    data = np.loadtxt(pred, delimiter=",", skiprows=1)
    assert pred.read_text().splitlines()[0] == "time_s,force_mN"
    ref = np.loadtxt(force_csv, delimiter=",", skiprows=1)
    np.testing.assert_allclose(data[:, 1], ref[:, 2], atol=1e-6 * np.abs(ref[:, 2]).max())
    # without the output column
    inp = write(tmp_path / "in.csv", ["time_s", "voltage_V"], ref[:, :2])
    rc, stdout, err = run("predict", out / "fit.json", "--data", inp, "--out", tmp_path / "p2.csv")
    assert rc == 0, err and "rmse" not in stdout
    rc, _, err = run("predict", out / "fit.json", "--data", inp, "--out", tmp_path / "p2.csv")
    assert rc == 2
    one_error(err, "exists")


def _bad_rows(force_csv):
    return [r.split(",") for r in force_csv.read_text().splitlines()[1:]]


@pytest.mark.parametrize(
    "kind, needles",
    [("nan", ("line 12", "force_mN", "finite")), ("inf", ("line 12", "voltage_V", "finite")),
     ("text", ("line 12", "not a number")), ("missing", ("no column 'force_mN'",)),
     ("backwards", ("line 12", "does not increase")), ("jitter", ("line 12", "non-uniform")),
     ("short", ("at least",)), ("units", ("force_N", "'mN'"))],
)  # fmt: skip
def test_bad_data_is_one_line_and_writes_nothing(tmp_path, force_csv, kind, needles):
    rows = _bad_rows(force_csv)
    header = ["time_s", "voltage_V", "force_mN"]
    if kind == "nan":
        rows[10][2] = "nan"
    elif kind == "inf":
        rows[10][1] = "inf"
    elif kind == "text":
        rows[10][2] = "oops"
    elif kind == "missing":
        header = ["time_s", "voltage_V", "force"]
    elif kind == "backwards":
        rows[10][0] = rows[9][0]
    elif kind == "jitter":
        rows[10][0] = str(float(rows[10][0]) + 0.1 * 2e-3)
    elif kind == "short":
        rows = rows[:8]
    elif kind == "units":
        header = ["time_s", "voltage_V", "force_N"]
    data = write(tmp_path / "bad.csv", header, rows)
    cfg = config(tmp_path)
    if kind == "units":
        cfg = config(tmp_path, ('output = "force_mN"', 'output = "force_N"'))
    out = tmp_path / "out"
    rc, _, err = run("fit", cfg, "--data", data, "--out", out)
    assert rc == 2
    one_error(err, *needles)
    assert not out.exists()


def test_small_jitter_is_accepted(force_csv):
    rows = np.loadtxt(force_csv, delimiter=",", skiprows=1)
    rows[10, 0] += 5e-4 * 2e-3  # 5e-4 relative, inside SPEC §7's 1e-3
    assert check_time_base(rows[:, 0]) == pytest.approx(2e-3)
    rows[10, 0] += 1e-3 * 2e-3  # now 1.5e-3 relative: refused
    with pytest.raises(FitError, match="line 12: non-uniform"):
        check_time_base(rows[:, 0])


def test_unit_conversion(tmp_path, force_csv):
    ref = np.loadtxt(force_csv, delimiter=",", skiprows=1)
    path = write(tmp_path / "n.csv", ["time_ms", "voltage_V", "force_N"],
                 np.column_stack([ref[:, 0] * 1e3, ref[:, 1], ref[:, 2] * 1e-3]))  # fmt: skip
    rec = load_record(path, time="time_ms", input="voltage_V", output="force_N",
                      units=dict(time="ms", input="V", output="N"), model_units=UNITS)  # fmt: skip
    np.testing.assert_allclose(rec.y, ref[:, 2], rtol=1e-9)
    np.testing.assert_allclose(rec.t, ref[:, 0], rtol=1e-9, atol=1e-12)
    path = write(tmp_path / "m.csv", ["time_ms", "voltage_V", "force"], np.loadtxt(path,
                 delimiter=",", skiprows=1))  # fmt: skip
    with pytest.raises(FitError, match="cannot be converted"):
        load_record(path, time="time_ms", input="voltage_V", output="force",
                    units=dict(time="ms", input="V", output="V"), model_units=UNITS)  # fmt: skip


@pytest.mark.parametrize(
    "replacement, needles",
    [(("a1 = { value = 1.0, lower = 0.0 }", "a1 = { value = 5.0, lower = 0.0, upper = 2.0 }"),
      ("params.a1", "not strictly inside")),
     (("a1 = { value = 1.0, lower = 0.0 }", "a1 = { value = 1.0, lowr = 0.0 }"),
      ("params.a1.lowr",)),
     (('name = "force"', 'name = "forse"'), ("model.name",)),
     (("starts = 1", "starts = 0"), ("optimizer.starts",)),
     (("[params]", "[params]\nq = 1.0"), ("params.q",))],
)  # fmt: skip
def test_bad_config_is_one_line(tmp_path, force_csv, replacement, needles):
    out = tmp_path / "out"
    rc, _, err = run("fit", config(tmp_path, replacement), "--data", force_csv, "--out", out)
    assert rc == 2
    one_error(err, *needles)
    assert not out.exists()


def test_no_data_and_existing_output(tmp_path, force_csv):
    rc, _, err = run("fit", config(tmp_path), "--out", tmp_path / "o")
    assert rc == 2
    one_error(err, "--data")
    out = tmp_path / "full"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    rc, _, err = run("fit", config(tmp_path), "--data", force_csv, "--out", out)
    assert rc == 2
    one_error(err, "--force")
    assert (out / "keep.txt").exists()


def test_ready_configs_parse():
    from piezojax.config.fit import load_fit_config

    for name in ("fit_force", "fit_piezo", "fit_boucwen_benchmark"):
        cfg = load_fit_config(ROOT / "configs" / f"{name}.toml")
        assert cfg.model.name in ("force", "displacement", "oscillator")
        for s in cfg.specs.values():
            s.check()
    bw = load_fit_config(ROOT / "configs" / "fit_boucwen_benchmark.toml")
    truth = dict(m=2.0, c=10.0, k=5e4, A=5e4, B=800.0, Gamma=-1100.0)
    for n, v in truth.items():  # SPEC §7: never start from the truth
        assert bw.specs[n].value != v


@pytest.mark.slow
def test_benchmark_config_fits(tmp_path, shared_data):
    rc, stdout, err = run("fit", ROOT / "configs" / "fit_boucwen_benchmark.toml", "--out",
                          tmp_path / "bw")  # fmt: skip
    assert rc == 0, err
    s = json.loads((tmp_path / "bw" / "fit.json").read_text())
    assert s["converged"] and s["rmse"] < 8e-6
    assert s["params"]["k"] == pytest.approx(5e4, rel=0.01)


@pytest.mark.slow
def test_piezo_config_fits_and_predicts_the_held_out_second(tmp_path, shared_data):
    """The measured actuator: the ready config converges (loop form, fitted initial state) and
    the free run predicts 7 <= t < 8 s to NRMSE < 0.6 % (noise floor 0.36 %; measured 0.43 %);
    fit.json carries the classical parameters."""
    rc, stdout, err = run("fit", ROOT / "configs" / "fit_piezo.toml", "--out", tmp_path / "pz")
    assert rc == 0, err
    s = json.loads((tmp_path / "pz" / "fit.json").read_text())
    assert s["converged"], s["message"]
    assert s["nrmse"] < 0.006
    phys = s["physical_params"]
    assert phys["d_p"] == pytest.approx(s["params"]["k"] + phys["A"], rel=1e-12)
    data = shared_data / "piezo_displacement" / "piezo_150V_1Hz_train.csv"
    rec = load_record(data, time="time_s", input="voltage_V", output="displacement_um",
                      units=dict(time="s", input="V", output="um"),
                      model_units=dict(time="s", input="V", output="um"), t_start=3.5)  # fmt: skip
    src = tmp_path / "tail.csv"
    write(src, ["time_s", "voltage_V", "displacement_um"], zip(rec.t, rec.u, rec.y, strict=True))
    rc, stdout, err = run("predict", tmp_path / "pz" / "fit.json", "--data", src, "--out",
                          tmp_path / "pred.csv")  # fmt: skip
    assert rc == 0, err
    pred = np.genfromtxt(tmp_path / "pred.csv", delimiter=",", names=True)
    test = rec.t >= 7.0
    e = pred["displacement_um"][test] - rec.y[test]
    assert np.sqrt(np.mean(e**2)) / np.std(rec.y[test]) < 0.006
