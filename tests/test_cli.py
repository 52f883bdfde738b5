"""The command line: ``piezojax simulate`` writes its files, refuses to overwrite, and reports every
expected failure as one line with the right exit code (run in-process through ``main``)."""

import contextlib
import csv
import io
import json
import math
import os
import pathlib
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest

import piezojax
from piezojax import cli
from piezojax.cli import common as cli_common
from piezojax.config.simulation import load_config
from piezojax.sim.diagnostics import SimulationDiverged
from piezojax.sim.metrics import trajectory_metrics
from piezojax.sim.run import simulate
from piezojax.sim.settings import SIGNAL_NAMES

PAPER = pathlib.Path(__file__).resolve().parents[1] / "configs" / "paper.toml"
REQUIRED_COLUMNS = ("t", "f", "f_ref", "e", "u", "u_dot", "h", "f_hat", "h_hat", "delta",
                    "delta_hat")  # fmt: skip
REQUIRED_METRICS = ("iae", "ise", "max_abs_e_after_1s", "u_min", "u_max", "barrier_held")


def paper_variant(
    tmp_path: pathlib.Path, name: str, *replacements: tuple[str, str]
) -> pathlib.Path:
    """configs/paper.toml with textual replacements (each must apply), written to tmp_path."""
    text = PAPER.read_text()
    for old, new in replacements:
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / name
    path.write_text(text)
    return path


def run(*argv: str) -> tuple[int, str, str]:
    """``main(argv)`` with stdout and stderr captured."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def assert_one_error_line(err: str, *needles: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("piezojax: error: "), err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], f"{needle!r} not in {lines[0]!r}"
    return lines[0]


SHORT = ("t_end = 10.0", "t_end = 1.0")


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """One ``piezojax simulate`` of the paper config shortened to 1 s."""
    tmp = tmp_path_factory.mktemp("short")
    config = paper_variant(tmp, "short.toml", SHORT)
    out = tmp / "out"
    rc, stdout, stderr = run("simulate", config, "--out", out)
    return dict(config=config, out=out, rc=rc, stdout=stdout, stderr=stderr)


# --------------------------------------------------------------------------------------------
# simulate: the files


def test_simulate_succeeds_and_prints_a_summary(short_run):
    assert short_run["rc"] == 0, short_run["stderr"]
    assert short_run["stderr"] == ""
    s = short_run["stdout"]
    assert "iae = " in s and "max|e| after 1 s = " in s and "barrier held: yes" in s
    assert str(short_run["out"]) in s


def test_trajectory_csv_has_every_signal(short_run):
    path = short_run["out"] / "trajectory.csv"
    with path.open() as fh:
        header = next(csv.reader(fh))
    assert header == list(SIGNAL_NAMES) and header[0] == "t"
    assert set(REQUIRED_COLUMNS) <= set(header)
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    assert data.shape == (1001, len(SIGNAL_NAMES))
    t = data[:, 0]
    np.testing.assert_allclose(t, np.linspace(0.0, 1.0, 1001), atol=1e-12)
    assert np.all(np.isfinite(data))


def test_metrics_and_csv_agree_with_the_python_api(short_run):
    cfg = load_config(short_run["config"])
    traj = simulate(cfg.params, cfg.scenario, cfg.settings)
    expected = trajectory_metrics(traj, cfg.params.controller.l)
    got = json.loads((short_run["out"] / "metrics.json").read_text())
    assert set(REQUIRED_METRICS) <= set(got) and set(expected) <= set(got)
    assert got["barrier_held"] is True and got["finite"] is True
    assert got["first_violation_time"] == "inf"  # JSON has no inf: io writes it as a string
    for k, v in expected.items():
        v = np.asarray(v).item()
        if isinstance(v, bool) or not math.isfinite(v):
            continue
        # Same process, same compiled function, same inputs: bit-for-bit up to JSON's repr.
        assert got[k] == v, k
    r = got["run"]
    assert (r["mode"], r["method"], r["dt"], r["t_end"]) == ("paper", "dopri5", 1e-3, 1.0)
    assert r["piezojax_version"] == piezojax.__version__ and r["wall_time_s"] > 0
    # The CSV keeps 10 significant digits (io.write_csv's default).
    data = np.loadtxt(short_run["out"] / "trajectory.csv", delimiter=",", skiprows=1)
    for i, name in enumerate(SIGNAL_NAMES):
        np.testing.assert_allclose(data[:, i], np.asarray(traj[name]), rtol=1e-9, atol=1e-12)


def test_config_is_copied_verbatim(short_run):
    copied = (short_run["out"] / "config.toml").read_bytes()
    assert copied == short_run["config"].read_bytes()


def test_figures_are_written(short_run):
    pngs = sorted(short_run["out"].glob("*.png"))
    assert pngs, "no figures"
    for p in pngs:
        head = p.read_bytes()[:8]
        assert head == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 1000, p
    assert f"{len(pngs)} figure(s)" in short_run["stdout"]


def test_no_temporary_files_left(short_run):
    hidden = [p.name for p in short_run["out"].iterdir() if p.name.startswith(".")]
    assert hidden == [".piezojax-output"]  # the marker of a directory piezojax wrote
    assert not [p for p in short_run["out"].parent.iterdir() if p.name.startswith(".")]


# --------------------------------------------------------------------------------------------
# simulate: the output directory


def test_existing_output_dir_needs_force(tmp_path, short_run):
    config = paper_variant(tmp_path, "short.toml", SHORT)
    out = tmp_path / "out"
    shutil.copytree(short_run["out"], out)  # a directory that a run of piezojax wrote
    (out / "old.txt").write_text("from the previous run")
    rc, stdout, stderr = run("simulate", config, "--out", out)
    assert rc == 2 and stdout == ""
    assert_one_error_line(stderr, "--force", str(out))
    assert (out / "old.txt").is_file()  # nothing touched
    rc, stdout, stderr = run("simulate", config, "--out", out, "--force")
    assert rc == 0, stderr
    assert not (out / "old.txt").exists()  # a directory piezojax wrote is replaced whole
    assert (out / "trajectory.csv").is_file() and (out / "metrics.json").is_file()


def test_empty_output_dir_is_fine_and_file_is_refused(tmp_path, short_run):
    # An existing empty directory needs no --force; a file in its place is refused.
    path = tmp_path / "a_file"
    path.write_text("x")
    rc, _, stderr = run("simulate", short_run["config"], "--out", path, "--force")
    assert rc == 2
    assert_one_error_line(stderr, "not a directory")


# --------------------------------------------------------------------------------------------
# Errors and warnings


def test_bad_config_is_one_line_naming_the_key(tmp_path):
    config = paper_variant(tmp_path, "bad.toml", SHORT, ("k1 = 120.0", "k1 = -120.0"))
    out = tmp_path / "out"
    rc, stdout, stderr = run("simulate", config, "--out", out)
    assert rc == 2 and stdout == ""
    assert_one_error_line(stderr, "controller.k1")
    assert not out.exists()  # refused before anything was written


def test_unknown_key_and_broken_toml(tmp_path):
    config = paper_variant(tmp_path, "typo.toml", ("kappa = 0.09", "kapa = 0.09"))
    rc, _, stderr = run("simulate", config, "--out", tmp_path / "o")
    assert rc == 2
    assert_one_error_line(stderr, "reference.kapa")
    broken = tmp_path / "broken.toml"
    broken.write_text("[plant\n")
    rc, _, stderr = run("simulate", broken, "--out", tmp_path / "o")
    assert rc == 2
    assert_one_error_line(stderr, "not valid TOML")


def test_missing_config_file(tmp_path):
    rc, _, stderr = run("simulate", tmp_path / "nope.toml", "--out", tmp_path / "o")
    assert rc == 2
    assert_one_error_line(stderr, "nope.toml", "not found")


def test_diverging_simulation_exits_1_and_names_the_time(tmp_path):
    # A huge disturbance with a coarse step: the state overflows to inf within a few steps
    # (the letter's (36) as printed does not do this, see the next test).
    config = paper_variant(
        tmp_path, "diverge.toml", ("gain = 1.0", "gain = 1e6"), ("t_end = 10.0", "t_end = 2.0"),
        ("dt = 1e-3", "dt = 0.05"),
    )  # fmt: skip
    out = tmp_path / "out"
    rc, stdout, stderr = run("simulate", config, "--out", out)
    assert rc == 1, stderr
    line = assert_one_error_line(stderr, "non-finite", "t = ", "dt")
    t = float(line.split("t = ")[1].split()[0])
    assert 0.0 < t < 2.0
    assert not out.exists()


@pytest.mark.slow
def test_letter_eq36_goes_far_off_but_stays_finite(tmp_path):
    """The letter's (36) as printed (feedback from f_hat, SPEC §6.5): e(0) = -2 is outside the
    barrier; the loop runs away (SPEC: f(10) of order -100 mN) but never overflows, so it is a
    successful simulation whose barrier did not hold, not a divergence."""
    config = paper_variant(
        tmp_path, "eq36.toml", ('kind = "blf"', 'kind = "blf"\nfeedback = "estimate"'),
        ("h = 2.0", "h = 2.0\nallow_outside_barrier = true"),
    )  # fmt: skip
    rc, stdout, stderr = run("simulate", config, "--out", tmp_path / "out")
    assert rc == 0, stderr
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["finite"] is True and m["barrier_held"] is False
    # metrics measure the true error f - f^d (e(0) = -0.5, inside), which leaves the barrier soon
    assert 0.0 < m["first_violation_time"] < 1.0
    assert "barrier held: no" in stdout
    f = np.loadtxt(tmp_path / "out" / "trajectory.csv", delimiter=",", skiprows=1, usecols=1)
    assert f[-1] < -50.0


def test_warnings_are_one_line_each(tmp_path):
    config = paper_variant(
        tmp_path, "warn.toml", ("set = 1 ", 'set = 2\nsource = "file" '),
        ("K3 = 200.0", "k_o = 66.594510"), ("l_o = 10.2", "l_o = 10.3"),
        ("t_end = 10.0", "t_end = 2.0"), ("dt = 1e-3", "dt = 0.05"),
    )  # fmt: skip
    rc, stdout, stderr = run("simulate", config, "--out", tmp_path / "out")
    assert rc == 0, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 2 and all(x.startswith("piezojax: warning: ") for x in lines), stderr
    assert "Gamma" in stderr and "S is not positive definite" in stderr


def test_usage_errors():
    rc, _, stderr = run()
    assert rc == 2 and "simulate" in stderr
    rc, _, stderr = run("simulate", "x.toml")
    assert rc == 2 and "--out" in stderr
    rc, _, stderr = run("frobnicate")
    assert rc == 2 and "invalid choice" in stderr


def test_version_and_help():
    rc, stdout, _ = run("--version")
    assert rc == 0 and stdout.strip() == f"piezojax {piezojax.__version__}"
    rc, stdout, _ = run("simulate", "--help")
    assert rc == 0 and "--force" in stdout and "CONFIG.toml" in stdout


# --------------------------------------------------------------------------------------------
# The plumbing: float64 at the entry point, the subcommand registry, error mapping


def test_load_enables_x64_for_a_float64_config(tmp_path, x64_disabled):
    cfg32 = paper_variant(tmp_path, "f32.toml", ('dtype = "float64"', 'dtype = "float32"'))
    assert cli_common.load(cfg32)[0].params.plant.A.dtype == np.float32
    assert not jax.config.jax_enable_x64  # a float32 config leaves JAX as it is
    config, source = cli_common.load(PAPER)
    assert config.params.plant.A.dtype == np.float64 and source == PAPER.read_bytes()
    assert jax.config.jax_enable_x64


def test_a_config_read_from_a_pipe_is_read_once(tmp_path):
    # `piezojax simulate <(...)`: a FIFO yields its bytes once; reading it for the dtype first
    # left nothing for the parse ("missing section")
    import threading

    fifo = tmp_path / "config.fifo"
    os.mkfifo(fifo)
    text = PAPER.read_bytes()

    def feed():  # one writer, once, as the shell's <(...)
        with open(fifo, "wb") as f:
            f.write(text)

    done = threading.Event()

    def watchdog():  # a second read would wait for a writer for ever: end it with EOF instead
        if not done.wait(20.0):
            os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))

    writer = threading.Thread(target=feed, daemon=True)
    guard = threading.Thread(target=watchdog, daemon=True)
    writer.start()
    guard.start()
    try:
        config, source = cli_common.load(fifo)
    finally:
        done.set()
    writer.join(20.0)
    assert source == text and config.settings.t_end == 10.0
    # a pipe has no folder: its relative paths start from the current directory
    assert cli_common.config_folder(fifo) == pathlib.Path.cwd()
    assert cli_common.config_folder(PAPER) == PAPER.resolve().parent


@pytest.fixture
def probe_command():
    """A throw-away subcommand that raises what it is told to (removed afterwards)."""
    raised = {
        "value": ValueError("bad value\non two lines"),
        "diverged": SimulationDiverged("blew up at t = 3 s"),
        "missing": FileNotFoundError(2, "No such file or directory", "/no/such"),
    }

    def probe(args) -> int:
        """A probe."""
        if args.what == "warn":
            import warnings

            warnings.warn("first", stacklevel=1)
            warnings.warn("first", stacklevel=1)
            warnings.warn("second\nline", stacklevel=1)
            return 0
        if args.what in raised:
            raise raised[args.what]
        return int(args.what)

    cli_common.subcommand("_probe", "test probe", cli_common.arg("what"))(probe)
    try:
        yield
    finally:
        del cli_common.SUBCOMMANDS["_probe"]


def test_subcommands_plug_in_as_one_function(probe_command):
    assert run("_probe", "0")[0] == 0
    assert run("_probe", "7")[0] == 7
    with pytest.raises(ValueError, match="twice"):
        cli_common.subcommand("_probe", "again")(lambda args: 0)


@pytest.mark.parametrize(
    "what, code, needle",
    [("value", 2, "bad value on two lines"), ("diverged", 1, "t = 3 s"),
     ("missing", 2, "/no/such")],
)  # fmt: skip
def test_error_mapping(probe_command, what, code, needle):
    rc, _, stderr = run("_probe", what)
    assert rc == code
    assert_one_error_line(stderr, needle)


def test_warning_lines_are_deduplicated(probe_command):
    rc, _, stderr = run("_probe", "warn")
    assert rc == 0
    assert stderr.splitlines() == ["piezojax: warning: first", "piezojax: warning: second line"]


# --------------------------------------------------------------------------------------------
# The installed entry points


def test_console_script_and_python_m():
    script = pathlib.Path(sys.executable).parent / "piezojax"
    if script.exists():
        res = subprocess.run([script, "--version"], capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr
        assert res.stdout.strip() == f"piezojax {piezojax.__version__}"
    res = subprocess.run([sys.executable, "-m", "piezojax", "--help"], capture_output=True,
                         text=True, timeout=120)  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "simulate" in res.stdout and res.stdout.startswith("usage: piezojax")
