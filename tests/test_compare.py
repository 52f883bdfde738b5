"""``piezojax.compare`` and ``piezojax compare``: the table's formulas, the files written, and the
one-line errors on bad input (exit 2, nothing written)."""

import contextlib
import io
import json
import math
import pathlib

import numpy as np
import pytest

from piezojax import cli
from piezojax.config.common import ConfigError
from piezojax.config.compare import load_compare_config
from piezojax.identify.compare import information_criteria
from piezojax.identify.models import DISPLACEMENT
from piezojax.identify.records import Record
from piezojax.identify.simulate import predict

ROOT = pathlib.Path(__file__).resolve().parents[1]
BW = dict(alpha1=1.0, alpha2=0.01, k=0.13, a=1.5e-4, g=9e-6, B=1.1e-3, offset=-0.1, rho0=0.0,
          q0=0.0)  # fmt: skip


def run(*argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def one_error(err, *needles):
    lines = [ln for ln in err.splitlines() if ln.startswith("piezojax: error:")]
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], (n, lines[0])


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A short synthetic displacement record (classical model, 2 Hz sine from rest) and a
    compare file over two fit configs (classical, sparse regression): fit 0.5-1.5 s, held out
    1.5-2 s."""
    d = tmp_path_factory.mktemp("compare")
    t = np.arange(0.0, 2.0, 1e-3)
    u = 120 * np.sin(2 * np.pi * 2 * t)
    y = predict(DISPLACEMENT, BW, Record(t, u))
    y = y + 0.01 * np.random.default_rng(0).standard_normal(t.size)
    lines = ["time_s,voltage_V,displacement_um"] + [f"{a:.6f},{b:.6f},{c:.8f}" for a, b, c in
                                                    zip(t, u, y, strict=True)]  # fmt: skip
    (d / "rec.csv").write_text("\n".join(lines) + "\n")
    fast = (
        "\n[optimizer]\nwarm_start_steps = 0\nmax_iterations = 15\nstarts = 1\nprogress = false\n"
    )
    data = '[data]\nfile = "rec.csv"\nt_start = 0.5\nt_end = 1.5\n'
    (d / "bw.toml").write_text('[model]\nname = "displacement"\n' + data + """
[params]
rho0 = { value = 0.0, fixed = false, scale = 1.0 }
q0 = { value = 0.0, fixed = false, scale = 1.0 }
""" + fast)  # fmt: skip
    (d / "sparse.toml").write_text('[model]\nname = "sparse_regression"\n' + data + """
[params]
rho0 = { value = 0.0, fixed = false, scale = 1.0 }
""" + fast)  # fmt: skip
    (d / "compare.toml").write_text("""[compare]
configs = ["bw.toml", "sparse.toml"]
labels = ["classical", "sparse"]
test_start = 1.5
test_end = 2.0
""")
    return d


def test_information_criteria():
    aic, bic = information_criteria(2.0, 1000, 5)
    ll = 1000 * math.log(2.0 / 1000)
    assert aic == pytest.approx(ll + 10) and bic == pytest.approx(ll + 5 * math.log(1000))


@pytest.mark.slow
def test_compare_cli_writes_its_files_and_refuses_an_existing_dir(setup, tmp_path):
    out = tmp_path / "cmp"
    rc, so, se = run("compare", setup / "compare.toml", "--out", out)
    assert rc == 0, se
    for f in ("compare.json", "compare.csv", "compare.md", "loops.png"):
        assert (out / f).is_file(), f
    s = json.loads((out / "compare.json").read_text())
    rows = {r["label"]: r for r in s["rows"]}
    assert set(rows) == {"classical", "sparse"}
    assert s["test_window"] == [1.5, 2.0]
    bw = rows["classical"]
    # the classical model generated the data (1 % noise of ~0.7 std): it fits to the noise
    assert bw["nrmse_test"] < 0.03 and bw["n_params"] == 8
    assert bw["params"]["alpha2"] == pytest.approx(BW["alpha2"], rel=0.05)
    n, k = bw["n_train"], bw["n_params"]
    ssr = bw["rmse_train"] ** 2 * n
    assert bw["aic"] == pytest.approx(n * math.log(ssr / n) + 2 * k)
    assert min(r["delta_aic"] for r in s["rows"]) == 0.0
    assert s["best"] in rows
    assert "classical" in (out / "compare.md").read_text()
    assert (out / "compare.csv").read_text().splitlines()[0].startswith("label,n_params")

    before = sorted(p.name for p in out.iterdir())
    rc, so, se = run("compare", setup / "compare.toml", "--out", out)
    assert rc == 2
    one_error(se, "already exists", "--force")
    assert sorted(p.name for p in out.iterdir()) == before


def test_compare_cli_list_of_fit_configs(setup, tmp_path):
    spec = load_compare_config([setup / "bw.toml", setup / "sparse.toml"])
    assert [e.label for e in spec.entries] == ["bw", "sparse"]
    assert spec.test_start is None  # default: from the end of the fit windows


def test_compare_unknown_model(setup, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text((setup / "bw.toml").read_text().replace('"displacement"', '"bouc_wen_9"'))
    out = tmp_path / "out"
    rc, _, se = run("compare", bad, "--out", out, "--data", setup / "rec.csv")
    assert rc == 2
    one_error(se, "model.name", "bouc_wen_9")
    assert not out.exists()


def test_compare_missing_file_and_unknown_key(setup, tmp_path):
    out = tmp_path / "out"
    rc, _, se = run("compare", tmp_path / "nope.toml", "--out", out)
    assert rc == 2
    one_error(se, "nope.toml")
    bad = tmp_path / "cmp.toml"
    bad.write_text((setup / "compare.toml").read_text() + "holdout = 3\n")
    rc, _, se = run("compare", bad, "--out", out)
    assert rc == 2
    one_error(se, "compare.holdout")
    missing = tmp_path / "cmp2.toml"
    missing.write_text('[compare]\nconfigs = ["does_not_exist.toml"]\n')
    with pytest.raises(ConfigError, match="not found"):
        load_compare_config([missing])
    assert not out.exists()
