"""Hostile input to ``fit`` and ``compare`` (issue 19, items 8-11): a fit that did not converge
says so and exits 1; overflowing data and absurd starts give a line that says what failed and
what to try, not ``SVD did not converge``; spreadsheet CSV files (BOM, CRLF) are read, duplicate
column names and undecodable files are refused with the file named; the Prandtl-Ishlinskii fit's
physical parameters (lists) are printed."""

import json
import math
import pathlib
import re

import jax.numpy as jnp
import numpy as np
import pytest
from test_cli import run
from test_identify import GAUGED

from piezojax.identify.engine import fit
from piezojax.identify.model import FitError, FitOptions, Model, ParamSpec
from piezojax.identify.models import DISPLACEMENT, FORCE
from piezojax.identify.records import Record, load_record
from piezojax.identify.simulate import predict

ROOT = pathlib.Path(__file__).resolve().parents[1]
FORCE_TRUTH = dict(a1=1.036, a2=0.828, a3=0.2215, Ahat=0.0836, B=0.406, Gammahat=0.00833,
                   delta=0.0, f0=0.2, h0=0.05)  # fmt: skip
QUICK = FitOptions(progress=False, warm_start_steps=0, starts=1, max_iterations=40)
HEADER = ["time_s", "voltage_V", "force_mN"]
UNITS = dict(time="s", input="V", output="mN")


def errors(err):
    """The ``piezojax: error:`` lines of stderr (no traceback may be there)."""
    assert "Traceback" not in err, err
    return [ln for ln in err.splitlines() if ln.startswith("piezojax: error:")]


def one_error(err, *needles):
    lines = errors(err)
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def force_record(n=400, dt=2e-3):
    t = np.arange(n) * dt
    u = 30 * (np.sin(2 * np.pi * 0.7 * t) + np.sin(2 * np.pi * 1.9 * t + 1.0))
    return t, u, predict(FORCE, FORCE_TRUTH, Record(t, u))


def write_csv(path, header, columns, *, newline="\n", bom=False):
    rows = zip(*columns, strict=True)
    lines = [",".join(header)] + [",".join(f"{v:.17g}" for v in row) for row in rows]
    path.write_bytes((("\ufeff" if bom else "") + newline.join(lines) + newline).encode())
    return path


def fit_config(tmp_path, name="fit.toml", iterations=40):
    text = (ROOT / "configs" / "fit_force.toml").read_text()
    text = text.replace("warm_start_steps = 100", "warm_start_steps = 0\nprogress = false")
    text = text.replace("starts = 4", "starts = 1")
    text = text.replace("max_iterations = 100", f"max_iterations = {iterations}")
    path = tmp_path / name
    path.write_text(text)
    return path


# -- item 8: a fit that did not converge says so -----------------------------------------------


def test_output_whose_squares_overflow_is_refused_before_fitting(tmp_path):
    """Output values near 1e300: the loss (a sum of squares) overflows float64. Fitting it
    reported "converged": true with rmse inf and the initial guess, exit 0."""
    t, u, y = force_record()
    data = write_csv(tmp_path / "huge.csv", HEADER, (t, u, y * 1e300))
    out = tmp_path / "out"
    rc, _, err = run("fit", fit_config(tmp_path), "--data", data, "--out", out)
    assert rc == 2
    one_error(err, "huge.csv", "overflows float64", "output_unit")
    assert not out.exists()
    with pytest.raises(FitError, match="overflows float64"):
        fit(FORCE, [Record(t, u, y * 1e300)], None, QUICK)


def test_a_loss_that_is_never_finite_is_not_convergence():
    """Input x 1e300: the model overflows from every start. LM's damping then runs to its
    limit without a step (status 4, once counted as converged) and the SVD of the NaN Jacobian
    raised ``SVD did not converge``."""
    t, u, y = force_record()
    with pytest.warns(UserWarning, match="did not converge"):
        res = fit(FORCE, [Record(t, u * 1e300, y)], None, QUICK)
    assert not res.converged
    assert "loss is not finite at any of the 1 start" in res.message
    assert "initial guess a1 = 1" in res.message and "t = " in res.message
    assert all(math.isnan(res.std_errors[n]) for n in res.free_names)
    assert res.std_errors["delta"] is None  # fixed


def test_absurd_start_says_which_start_and_what_to_try():
    """k = 1e12, B = 1e6 on the displacement model: the output overflows at the first
    samples (was ``SVD did not converge``)."""
    t = np.arange(0, 0.5, 1e-3)
    u = 100 * np.sin(2 * np.pi * 2 * t)
    truth = dict(alpha1=1.0, alpha2=0.01, k=0.13, a=1.5e-4, g=9e-6, B=1.1e-3, offset=0.0,
                 rho0=0.0, q0=0.0)  # fmt: skip
    y = predict(DISPLACEMENT, truth, Record(t, u))
    specs = dict(k=ParamSpec("k", 1e12, scale=0.1), B=ParamSpec("B", 1e6, scale=1e-3))
    with pytest.warns(UserWarning, match="did not converge"):
        res = fit(DISPLACEMENT, [Record(t, u, y)], specs, QUICK)
    assert not res.converged
    assert "k = 1e+12" in res.message and "B = 1e+06" in res.message
    assert "order of magnitude" in res.message


# x' = -x + u + sqrt(|c|): d/dc is infinite at c = 0, where the data put c.
SQRT = Model(
    name="sqrt", param_names=("a", "c", "x0"), initial_names=("x0",), state_names=("x",),
    vector_field=lambda p, x, w: (-p["a"] * x[0] + w[0] + jnp.sqrt(jnp.abs(p["c"])),),
    initial_state=lambda p: (p["x0"],), output=lambda p, x: x[0], input_name="u",
    output_name="y", input_unit="V", output_unit="V", input_sampling="linear",
    defaults=(ParamSpec("a", 1.0, 0.0, math.inf), ParamSpec("c", 0.0, scale=1.0),
              ParamSpec("x0", 0.0, fixed=True)),
    gauge="none",
)  # fmt: skip


def test_a_nonfinite_jacobian_at_the_optimum_is_not_convergence():
    """Finite loss, Jacobian infinite in c at the optimum: not converged, c named (the
    Jacobian's SVD raised ``SVD did not converge``)."""
    t = np.arange(0, 2.0, 1e-2)
    u = np.sin(3 * t)
    y = predict(SQRT, dict(a=1.0, c=0.0, x0=0.0), Record(t, u))
    with pytest.warns(UserWarning, match="did not converge"):
        res = fit(SQRT, [Record(t, u, y)], None, QUICK)
    assert np.isfinite(res.cost)
    assert not res.converged
    assert re.search(
        r"Jacobian at the optimum is not finite with respect to (a, )?c \(", res.message
    )
    assert "not differentiable" in res.message


def test_a_rank_deficient_fit_still_converges():
    """Decision: infinite error bars of a gauge left free are a verdict on the minimum (warned,
    near_null), not a failure to reach it."""
    gauged = GAUGED  # a and b enter only as a*b
    t = np.arange(0, 5.0, 1e-2)
    u = np.sin(3 * t) + np.sin(0.7 * t)
    y = predict(gauged, dict(a=2.0, b=1.0, x0=0.0), Record(t, u))
    with pytest.warns(UserWarning):
        res = fit(gauged, [Record(t, u, y)], None, QUICK)
    assert res.converged, res.message


def test_cli_fit_that_did_not_converge_exits_1_and_writes_converged_false(tmp_path):
    t, u, y = force_record()
    data = write_csv(tmp_path / "u.csv", HEADER, (t, u * 1e300, y))
    out = tmp_path / "out"
    rc, stdout, err = run("fit", fit_config(tmp_path), "--data", data, "--out", out)
    assert rc == 1
    one_error(err, "did not converge", "loss is not finite", "converged = false")
    assert "warning" not in err  # said once, as the error line
    s = json.loads((out / "fit.json").read_text())
    assert s["converged"] is False and "loss is not finite" in s["message"]
    # merely out of iterations: also exit 1
    data = write_csv(tmp_path / "ok.csv", HEADER, (t, u, y))
    rc, _, err = run("fit", fit_config(tmp_path, iterations=1), "--data", data, "--out",
                     tmp_path / "o2")  # fmt: skip
    assert rc == 1
    one_error(err, "did not converge in 1 Levenberg-Marquardt", "max_iterations")
    assert json.loads((tmp_path / "o2" / "fit.json").read_text())["converged"] is False


# -- item 10: records --------------------------------------------------------------------------


def test_spreadsheet_csv_with_bom_and_crlf_is_read(tmp_path):
    t, u, y = force_record(50)
    path = write_csv(tmp_path / "excel.csv", HEADER, (t, u, y), newline="\r\n", bom=True)
    rec = load_record(path, time="time_s", input="voltage_V", output="force_mN", units=UNITS,
                      model_units=UNITS)  # fmt: skip
    np.testing.assert_array_equal(rec.t, t)
    np.testing.assert_array_equal(rec.y, y)
    rec = load_record(path, time="time_s", input="voltage_V", output="force_mN", units=UNITS,
                      model_units=UNITS, output_required=False)  # fmt: skip
    np.testing.assert_array_equal(rec.u, u)


@pytest.mark.parametrize("sep, point", [(";", ","), ("\t", ","), ("\t", ".")])
def test_a_decimal_comma_locale_spreadsheet_csv_is_read(tmp_path, sep, point):
    # what a spreadsheet in a decimal-comma locale saves: semicolons (or tabs), 1,5 for 1.5
    t, u, y = force_record(50)
    lines = [sep.join(HEADER)] + [sep.join(f"{v:.17g}".replace(".", point) for v in row)
                                  for row in zip(t, u, y, strict=True)]  # fmt: skip
    path = tmp_path / "locale.csv"
    path.write_bytes(("\ufeff" + "\r\n".join(lines) + "\r\n").encode())
    rec = load_record(path, time="time_s", input="voltage_V", output="force_mN", units=UNITS,
                      model_units=UNITS)  # fmt: skip
    np.testing.assert_array_equal(rec.t, t)
    np.testing.assert_array_equal(rec.u, u)
    np.testing.assert_array_equal(rec.y, y)


@pytest.mark.parametrize("header, needle", [
    (["time_s", "voltage_V", "force_mN", "voltage_V"], "'voltage_V' appears twice in the header "
     "(columns 2 and 4)"),
    (["time_s", "time_s", "force_mN", "x"], "'time_s' appears twice"),
])  # fmt: skip
def test_duplicate_column_names_are_refused(tmp_path, header, needle):
    t, u, y = force_record(50)
    path = write_csv(tmp_path / "dup.csv", header, (t, u, y, y))
    with pytest.raises(FitError, match="dup.csv") as err:
        load_record(path, time="time_s", input="voltage_V", output="force_mN", units=UNITS,
                    model_units=UNITS)  # fmt: skip
    assert needle in str(err.value)
    # empty names (trailing commas of a spreadsheet) are not duplicates
    path = write_csv(tmp_path / "trail.csv", HEADER + ["", ""], (t, u, y, y, y))
    load_record(path, time="time_s", input="voltage_V", output="force_mN", units=UNITS,
                model_units=UNITS)  # fmt: skip


def _undecodable(tmp_path, kind):
    t, u, y = force_record(50)
    if kind == "binary":
        data = bytes(range(256)) * 8
    else:  # a Latin-1 file with a notes column
        lines = [",".join(HEADER + ["Bemerkung"])]
        lines += [f"{a},{b},{c},Größe µm" for a, b, c in zip(t, u, y, strict=True)]
        data = "\n".join(lines).encode("latin-1")
    path = tmp_path / f"{kind}.csv"
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("kind", ["binary", "latin1"])
def test_undecodable_data_is_named_in_fit_and_compare(tmp_path, kind):
    path = _undecodable(tmp_path, kind)
    cfg = fit_config(tmp_path)
    rc, _, err = run("fit", cfg, "--data", path, "--out", tmp_path / "o")
    assert rc == 2
    one_error(err, f"{kind}.csv", "not a UTF-8 text file")
    rc, _, err = run("compare", cfg, "--data", path, "--out", tmp_path / "c")
    assert rc == 2
    one_error(err, f"{kind}.csv", "not a UTF-8 text file")
    assert not (tmp_path / "o").exists() and not (tmp_path / "c").exists()


def test_undecodable_config_is_named_in_fit_and_compare(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe garbage")
    for argv in (("fit", bad), ("compare", bad), ("compare", fit_config(tmp_path), bad)):
        rc, _, err = run(*argv, "--out", tmp_path / "o")
        assert rc == 2, argv
        line = one_error(err, "bad.toml", "not a UTF-8 text file")
        assert line.count("bad.toml") == 1, line


# -- item 11: physical parameters that are lists -----------------------------------------------


@pytest.mark.slow
def test_prandtl_ishlinskii_fit_prints_its_physical_parameters(tmp_path, shared_data):
    """``piezojax fit configs/fit_piezo_pi.toml`` crashed with ``unsupported format string
    passed to list.__format__`` when printing the thresholds and weights (shortened here:
    0.1 s of the window, one LM iteration, so it need not converge)."""
    text = (ROOT / "configs" / "fit_piezo_pi.toml").read_text()
    data = shared_data / "piezo_displacement" / "piezo_150V_1Hz_train.csv"
    text = text.replace('file = "../../shared/data/piezo_displacement/piezo_150V_1Hz_train.csv"',
                        f'file = "{data.as_posix()}"')  # fmt: skip
    text = text.replace("t_end = 7.0", "t_end = 3.6")
    text = text.replace("max_iterations = 200", "max_iterations = 1\nprogress = false")
    text = text.replace("warm_start_steps = 50", "warm_start_steps = 0")
    cfg = tmp_path / "pi.toml"
    cfg.write_text(text)
    rc, stdout, err = run("fit", cfg, "--out", tmp_path / "pi")
    assert rc in (0, 1), err
    assert len(errors(err)) == rc  # exit 1 only with its one line (not converged in 1 step)
    line = next(ln for ln in stdout.splitlines() if "physical parameters" in ln)
    assert "thresholds_V = [0, 12.5, 25," in line and "weights_um_per_V = [" in line
    phys = json.loads((tmp_path / "pi" / "fit.json").read_text())["physical_params"]
    assert len(phys["weights_um_per_V"]) == 12
