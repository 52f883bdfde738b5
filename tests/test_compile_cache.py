"""The CLI's persistent compilation cache and ``run.timings`` (piezojax._xla.cache,
piezojax.cli.timing): a rerun hits the cache and gives the same bytes, the switches turn it off,
and an unwritable, corrupted or full cache never stops a run."""

import argparse
import json
import os
import pathlib
import shutil
import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from piezojax._xla import cache
from piezojax.cli.app import main
from piezojax.cli.common import reported_warnings, start_compile_cache
from piezojax.cli.timing import PHASES, Timings

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.toml"
SWEEP = ROOT / "configs" / "sweep_throughput.toml"


def short(tmp_path: pathlib.Path, source: pathlib.Path, *edits: tuple[str, str],
          name: str | None = None) -> pathlib.Path:  # fmt: skip
    """``source`` over 50 ms by Euler steps (small programs: quick compiles)."""
    text = source.read_text().replace("t_end = 10.0", "t_end = 0.05")
    text = text.replace('method = "dopri5"', 'method = "euler"')
    for old, new in edits:
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / (name or source.name)
    path.write_text(text)
    return path


def cli(*argv, cache_dir=None, keep_suite_cache=False, **env_extra) -> subprocess.CompletedProcess:
    """``python -m piezojax ARGV`` with the cache in ``cache_dir`` (the suite's own shared cache,
    unless ``keep_suite_cache``, and the switch removed from the environment)."""
    drop = (cache.ENV_DISABLE, cache.ENV_DIR) + (() if keep_suite_cache else
                                                   ("JAX_COMPILATION_CACHE_DIR",))  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k not in drop}
    if cache_dir is not None:
        env[cache.ENV_DIR] = str(cache_dir)
    env.update(env_extra)
    return subprocess.run([sys.executable, "-m", "piezojax", *map(str, argv)], env=env,
                          capture_output=True, text=True, timeout=600)  # fmt: skip


def run_block(out: pathlib.Path, name: str) -> dict:
    return json.loads((out / name).read_text())["run"]


def check_timings(t: dict) -> None:
    assert set(t) == {*PHASES, "total"}
    assert all(v >= 0 for v in t.values()), t
    # the phases are disjoint parts of the total (rounded to 1 ms each)
    assert sum(t[p] for p in PHASES) <= t["total"] + 0.001 * len(PHASES)


def test_a_rerun_hits_the_cache_and_a_corrupted_one_compiles_again(tmp_path):
    cfg = short(tmp_path, PAPER)
    store = tmp_path / "cache"
    first = cli("simulate", cfg, "--out", tmp_path / "a", "--no-figures", cache_dir=store)
    assert first.returncode == 0, first.stderr
    # without piezojax's own entries, the next run finds the machine code in JAX's cache: what
    # it keeps must still be a whole executable (XLA:CPU re-serializes a loaded one without
    # some kernels), which the run after it loads (below, "c")
    shutil.rmtree(store / "piezojax-executables")
    # a new value (not a new shape): the same programs
    cfg2 = short(tmp_path, PAPER, ("k1 = 120.0", "k1 = 130.0"), name="k1.toml")
    second = cli("simulate", cfg2, "--out", tmp_path / "b", "--no-figures", cache_dir=store)
    assert second.returncode == 0, second.stderr
    assert first.stderr == second.stderr == ""
    r1, r2 = run_block(tmp_path / "a", "metrics.json"), run_block(tmp_path / "b", "metrics.json")
    assert r1["compile_cache"]["dir"] == str(store) and not r1["compile_cache"]["hit"]
    assert r2["compile_cache"]["hits"] >= 1  # JAX's entries; the loop itself compiled afresh
    check_timings(r1["timings"])
    check_timings(r2["timings"])
    csv = [(tmp_path / o / "trajectory.csv").read_bytes() for o in "ab"]
    assert csv[0] != csv[1]  # the new gain was used
    assert not list((tmp_path / "a").glob("*.png"))  # --no-figures

    # the first config again, a new value after "b": every program from the cache
    again = cli("simulate", cfg, "--out", tmp_path / "c", "--no-figures", cache_dir=store)
    assert again.returncode == 0 and again.stderr == "", again.stderr
    r3 = run_block(tmp_path / "c", "metrics.json")
    assert r3["compile_cache"]["hit"] and r3["compile_cache"]["hits"] >= 1
    check_timings(r3["timings"])
    assert (tmp_path / "c" / "trajectory.csv").read_bytes() == csv[0]

    # every entry, JAX's and piezojax's, truncated: compiled again, the same bytes
    entries = [p for p in store.rglob("*") if p.is_file()]
    assert any(p.suffix == ".xla" for p in entries) and any(
        p.name.endswith("-cache") for p in entries
    )
    for p in entries:
        p.write_bytes(p.read_bytes()[:17])
    third = cli("simulate", cfg, "--out", tmp_path / "d", "--no-figures", cache_dir=store)
    assert third.returncode == 0, third.stderr
    lines = third.stderr.strip().splitlines()
    assert len(lines) == 1 and "compilation cache failed" in lines[0], lines
    assert (tmp_path / "d" / "trajectory.csv").read_bytes() == csv[0]


@pytest.mark.slow
def test_a_sweep_rerun_hits_the_cache_and_gives_the_same_bytes(tmp_path):
    cfg = short(tmp_path, SWEEP, ("draws = 100000", "draws = 4"))
    store = tmp_path / "cache"
    outs = [tmp_path / "a", tmp_path / "b"]
    for out in outs:
        res = cli("sweep", cfg, "--out", out, "--no-progress", cache_dir=store)
        assert res.returncode == 0, res.stderr
    r1, r2 = (run_block(o, "summary.json") for o in outs)
    assert not r1["compile_cache"]["hit"] and r2["compile_cache"]["hit"]
    check_timings(r2["timings"])
    assert (outs[0] / "sweep.csv").read_bytes() == (outs[1] / "sweep.csv").read_bytes()
    assert (outs[1] / "worst.png").is_file()
    assert list((store / "piezojax-executables").glob("sweep-*.xla"))


@pytest.mark.parametrize(("flag", "env", "enabled"), [(False, "", True), (False, "0", True),
                                                      (True, "", False), (False, "1", False)])  # fmt: skip
def test_the_switches_decide(monkeypatch, flag, env, enabled):
    calls = []
    monkeypatch.setattr(cache, "enable_compile_cache", lambda: calls.append("on"))
    monkeypatch.setattr(cache, "disable_compile_cache", lambda: calls.append("off"))
    monkeypatch.setattr(cache, "cache_dir", lambda: "/somewhere")
    monkeypatch.setenv(cache.ENV_DISABLE, env)
    start_compile_cache(argparse.Namespace(no_compile_cache=flag))
    assert calls == (["on"] if enabled else ["off"])


def test_help_documents_the_switches(capsys):
    assert main(["simulate", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--no-compile-cache" in text and cache.ENV_DISABLE in text and cache.ENV_DIR in text
    assert "--no-figures" in text


def test_an_unwritable_cache_warns_once_and_the_run_goes_on(tmp_path):
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("a file where the cache directory would be")
    cfg = short(tmp_path, PAPER)
    res = cli("simulate", cfg, "--out", tmp_path / "o", "--no-figures", cache_dir=blocker / "c",
              keep_suite_cache=True)  # fmt: skip
    assert res.returncode == 0, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "not writable" in lines[0] and cache.ENV_DIR in lines[0], lines
    assert (tmp_path / "o" / "trajectory.csv").is_file()
    assert not (blocker / "c").exists()


# --------------------------------------------------------------------------------------------
# In-process: the program store, the warnings, the compile-time arithmetic


def _program(x, scale):
    return {"y": jnp.cumsum(jnp.sin(x) * scale), "n": jnp.sum(x > 0)}


def test_a_stored_program_equals_the_direct_one(tmp_path, monkeypatch):
    monkeypatch.setattr(cache, "_executables", tmp_path)
    monkeypatch.setattr(cache, "_loaded", {})
    f = jax.jit(_program)
    args = (jnp.linspace(-1.0, 2.0, 7), jnp.asarray(0.5))
    made = cache.compiled(f, args, name="t", static="v1")
    assert len(list(tmp_path.glob("t-*.xla"))) == 1
    monkeypatch.setattr(cache, "_loaded", {})  # as a new process would
    loaded = cache.compiled(f, args, name="t", static="v1")
    other = (jnp.linspace(0.0, 3.0, 7), jnp.asarray(-2.0))  # new values, the same program
    for run in (made, loaded):
        for a in (args, other):
            got, want = run(*a), f(*a)
            for k in want:
                np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(want[k]))
    cache.compiled(f, (jnp.zeros(8), jnp.asarray(1.0)), name="t", static="v1")  # a new shape
    assert len(list(tmp_path.glob("t-*.xla"))) == 2


def test_a_program_that_does_not_serialize_is_marked_and_compiled_as_any(tmp_path, monkeypatch):
    monkeypatch.setattr(cache, "_executables", tmp_path)
    monkeypatch.setattr(cache, "_loaded", {})
    fresh = []
    monkeypatch.setattr(
        cache, "_compile_fresh", lambda lowered: fresh.append(1) or lowered.compile()
    )

    def refuse(run):
        raise NotImplementedError("serialize_executables with const_args")

    monkeypatch.setattr(cache.serialize_executable, "serialize", refuse)
    f = jax.jit(_program)
    args = (jnp.linspace(-1.0, 2.0, 7), jnp.asarray(0.5))
    first = cache.compiled(f, args, name="t", static="v1")
    assert not list(tmp_path.glob("t-*.xla")) and len(list(tmp_path.glob("t-*.unkept"))) == 1
    monkeypatch.setattr(cache, "_loaded", {})  # as a new process would
    second = cache.compiled(f, args, name="t", static="v1")
    assert fresh == [1]  # only the first compiled with JAX's cache off
    for run in (first, second):
        got, want = run(*args), f(*args)
        for k in want:
            np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(want[k]))


def test_a_full_disk_leaves_the_program_working(tmp_path, monkeypatch):
    monkeypatch.setattr(cache, "_executables", tmp_path)
    monkeypatch.setattr(cache, "_loaded", {})

    def full(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(cache.os, "replace", full)
    args = (jnp.arange(4.0), jnp.asarray(2.0))
    with pytest.warns(RuntimeWarning, match="persistent compilation cache.*No space left"):
        run = cache.compiled(jax.jit(_program), args, name="t", static=0)
    np.testing.assert_array_equal(np.asarray(run(*args)["y"]), np.cumsum(np.sin(args[0]) * 2.0))
    assert not [p for p in tmp_path.iterdir()]  # nothing half-written left


def test_cache_messages_fold_into_one_cli_warning(capsys):
    with reported_warnings():
        for key in ("a1", "b2", "c3"):
            warnings.warn(
                f"Error reading persistent compilation cache entry for '{key}': x", stacklevel=1
            )
        warnings.warn("an unrelated warning", stacklevel=1)
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2
    assert "compilation cache failed" in lines[0] and "an unrelated warning" in lines[1]


def test_compile_seconds_count_nested_spans_once():
    ev = cache.CacheEvents()
    ev.spans = [(0.0, 1.0), (0.2, 0.5), (2.0, 3.0), (2.5, 4.0)]
    assert ev.compile_seconds() == pytest.approx(3.0)
    assert ev.compile_seconds((0.5, 2.5)) == pytest.approx(1.0)


def test_timings_split_the_wall_time():
    t = Timings(started=0.0)
    t.events.spans = []
    with t.phase("compute"):
        pass
    with pytest.raises(ValueError, match="unknown phase"):
        with t.phase("compile"):
            pass
    d = t.as_dict()
    t.events.stop()
    check_timings(d)
