"""Output directories: ``--force`` replaces only what piezojax wrote, outputs appear whole or not
at all, an unwritable ``--out`` fails before the work, and Ctrl-C at any moment exits 130 with
one line and leaves nothing behind (issue: data safety)."""

import contextlib
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time

import pytest
from test_cli import SHORT, assert_one_error_line, paper_variant, run

from piezojax import io
from piezojax.cli import common as cli_common
from piezojax.io import MARKER, STAGING_SUFFIX, OutputDir, OutputExistsError, check_output_target

ROOT = pathlib.Path(__file__).resolve().parents[1]


def leftovers(parent: pathlib.Path) -> list[str]:
    """Hidden staging or trash directories that a run left beside its output."""
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


# --------------------------------------------------------------------------------------------
# What --force may replace (no JAX involved)


def test_refused_targets(tmp_path, monkeypatch):
    work = tmp_path / "work"
    (work / "sub").mkdir(parents=True)
    config = work / "cfg.toml"
    config.write_text("x")
    monkeypatch.chdir(work / "sub")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    (tmp_path / "home").mkdir()
    for target, why in [
        ("", "empty"),
        (".", "current directory"),
        (work / "sub", "current directory"),
        ("..", "parent of the current directory"),
        (tmp_path, "parent of the current directory"),
        (tmp_path / "home", "home directory"),
        ("~", "home directory"),
        ("/", "filesystem root"),
    ]:
        with pytest.raises(OutputExistsError, match=why):
            check_output_target(target, force=True)
    # a directory that holds an input of the run, even one that piezojax wrote
    other = tmp_path / "other"
    other.mkdir()
    (other / MARKER).write_text("")
    (other / "data.csv").write_text("t\n")
    with pytest.raises(OutputExistsError, match="holds an input"):
        check_output_target(other, force=True, inputs=[other / "data.csv"])
    monkeypatch.chdir(tmp_path / "home")
    with pytest.raises(OutputExistsError, match="holds an input"):
        check_output_target(work, force=True, inputs=[config])


def test_force_replaces_only_marked_directories(tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("years of work")
    with pytest.raises(OutputExistsError, match="--force"):
        check_output_target(foreign)
    with pytest.raises(OutputExistsError, match="not written by piezojax"):
        check_output_target(foreign, force=True)
    assert (foreign / "thesis.tex").read_text() == "years of work"
    empty = tmp_path / "empty"
    empty.mkdir()
    assert check_output_target(empty) == empty.resolve()  # an empty directory needs no --force


def test_staged_output_commits_whole_and_discards_cleanly(tmp_path):
    out = tmp_path / "out"
    first = OutputDir(out)
    assert leftovers(tmp_path) and not out.exists()  # staged beside it, nothing at --out yet
    (first / "a.txt").write_text("1")
    assert first.commit() == out
    assert (out / "a.txt").read_text() == "1" and (out / MARKER).is_file()
    assert leftovers(tmp_path) == []
    second = OutputDir(out, force=True)
    (second / "b.txt").write_text("2")
    assert (out / "a.txt").is_file()  # the old output stays until the new one is complete
    second.commit()
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "b.txt"]
    third = OutputDir(out, force=True)
    (third / "c.txt").write_text("3")
    io.discard_all()
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "b.txt"]
    assert leftovers(tmp_path) == []


def test_ctrl_c_just_after_the_staging_directory_is_made_removes_it(tmp_path, monkeypatch):
    # The Ctrl-C handler (another thread) runs discard_all while the staging directory has just
    # been made: it must still find it, whatever the worker does next.
    made = []
    real_mkdtemp = io.tempfile.mkdtemp

    def mkdtemp_then_interrupt(*args, **kwargs):
        path = real_mkdtemp(*args, **kwargs)
        handler = threading.Thread(target=io.discard_all, kwargs={"closing": True})
        handler.start()
        handler.join(0.2)  # done by now unless it waits for the registration
        made.append(handler)
        return path

    monkeypatch.setattr(io.tempfile, "mkdtemp", mkdtemp_then_interrupt)
    try:
        with contextlib.suppress(OSError):  # the marker's write may find the directory gone
            OutputDir(tmp_path / "out")
        made[0].join()
        assert leftovers(tmp_path) == []
        with pytest.raises(KeyboardInterrupt):  # and, the process ending, nothing more is made
            OutputDir(tmp_path / "again")
        assert leftovers(tmp_path) == []
    finally:
        io._CLOSING.clear()
        io._DISCARDED.clear()


def test_unwritable_location_fails_before_the_work(tmp_path):
    # /proc refuses new directories even to root (chmod would not stop root)
    with pytest.raises(OutputExistsError, match="cannot write"):
        OutputDir("/proc/piezojax-out")
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(OutputExistsError, match="cannot write"):
        OutputDir(blocker / "out")


# --------------------------------------------------------------------------------------------
# The CLI


def test_out_dot_with_force_deletes_nothing(tmp_path, monkeypatch):
    config = paper_variant(tmp_path, "short.toml", SHORT)
    (tmp_path / "notes.txt").write_text("mine")
    monkeypatch.chdir(tmp_path)
    before = sorted(os.listdir(tmp_path))
    for out in (".", "", str(tmp_path), ".."):
        rc, stdout, stderr = run("simulate", "short.toml", "--out", out, "--force")
        assert rc == 2 and stdout == "", (out, stderr)
        assert_one_error_line(stderr)
    assert sorted(os.listdir(tmp_path)) == before
    assert config.read_text() and (tmp_path / "notes.txt").read_text() == "mine"


def test_out_at_the_configs_directory_is_refused(tmp_path):
    cfgdir = tmp_path / "cfg"
    cfgdir.mkdir()
    config = paper_variant(cfgdir, "short.toml", SHORT)
    (cfgdir / MARKER).write_text("")  # even a directory marked as piezojax's
    rc, _, stderr = run("simulate", config, "--out", cfgdir, "--force")
    assert rc == 2
    assert_one_error_line(stderr, "holds an input")
    assert config.is_file()


def test_a_failure_while_writing_leaves_no_output(tmp_path, monkeypatch):
    from piezojax.plots import simulation as plots

    config = paper_variant(tmp_path, "short.toml", SHORT)
    real = plots.plot_simulation

    def fail_halfway(signals, out, **kw):
        (pathlib.Path(out) / "force.png").write_bytes(b"half")
        raise OSError(28, "No space left on device", str(out / "error.png"))

    monkeypatch.setattr(plots, "plot_simulation", fail_halfway)
    out = tmp_path / "out"
    rc, _, stderr = run("simulate", config, "--out", out)
    assert rc == 2
    assert_one_error_line(stderr, "No space left")
    assert not out.exists() and leftovers(tmp_path) == []
    monkeypatch.setattr(plots, "plot_simulation", real)
    rc, _, stderr = run("simulate", config, "--out", out)  # a rerun is not blocked
    assert rc == 0, stderr


def test_sweep_on_unwritable_location_fails_before_running(tmp_path, monkeypatch):
    from piezojax.studies import sweep

    def never(*a, **k):
        raise AssertionError("the sweep ran before --out was checked")

    monkeypatch.setattr(sweep, "run_sweep", never)
    rc, _, stderr = run("sweep", ROOT / "configs" / "sweep_throughput.toml", "--out",
                        "/proc/piezojax-sweep")  # fmt: skip
    assert rc == 2
    assert_one_error_line(stderr, "cannot write")


#: Runs its arguments with SIGINT's default action (an exec keeps it), even where this run
#: inherited it ignored (a suite started in the background by a non-interactive shell), as a
#: user's terminal gives it. (Not ``preexec_fn``: a fork of the multithreaded test process.)
DEFAULT_SIGINT = [sys.executable, "-c", "import os, signal, sys; "
                  "signal.signal(signal.SIGINT, signal.SIG_DFL); os.execv(sys.argv[1], sys.argv[1:])"]  # fmt: skip


def _interrupt_when(cmd: list[str], parent: pathlib.Path, ready, limit: float = 120.0):
    """Start ``cmd``, send SIGINT as soon as ``ready()`` holds, return (rc, stderr)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([*DEFAULT_SIGINT, *cmd], cwd=parent, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)  # fmt: skip
    t0 = time.monotonic()
    try:
        while not ready():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() - t0 < limit, "the run never reached the moment to interrupt"
            time.sleep(0.01)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc.returncode, err


def _staged(parent: pathlib.Path, name: str) -> list[pathlib.Path]:
    return [p for p in parent.glob(f".{name}.*{STAGING_SUFFIX}") if p.is_dir()]


@pytest.mark.parametrize(
    "command, moment", [("simulate", "compiling"), ("simulate", "writing"), ("sweep", "compiling")]
)
def test_ctrl_c_exits_130_and_leaves_nothing(tmp_path, command, moment):
    # "compiling": as soon as the staging directory exists, i.e. while JAX traces and compiles
    # (where a KeyboardInterrupt used to end in a segmentation fault); "writing": once the first
    # output file is in it, i.e. while the figures are drawn.
    if command == "simulate":
        config = paper_variant(tmp_path, "short.toml", SHORT)
    else:
        config = tmp_path / "sweep.toml"
        config.write_text((ROOT / "configs" / "sweep_throughput.toml").read_text())
    cmd = [sys.executable, "-m", "piezojax", command, str(config), "--out", "out"]

    def ready():
        staged = _staged(tmp_path, "out")
        if moment == "compiling":
            return bool(staged)
        return any((s / "trajectory.csv").exists() for s in staged)

    rc, err = _interrupt_when(cmd, tmp_path, ready)
    assert rc == cli_common.EXIT_INTERRUPTED, err
    assert err.strip().splitlines() == ["piezojax: error: interrupted"], err
    assert not (tmp_path / "out").exists()
    assert leftovers(tmp_path) == []
