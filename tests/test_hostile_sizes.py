"""Sizes that would exhaust the machine are refused before anything is allocated, with one line
that names the key, the estimate and what to do instead; what a run's memory does not depend on
(a sweep's indices) is streamed. The CLI cases run in a subprocess under an address-space limit
(``ulimit -v``), so that a regression fails the test instead of taking the machine down."""

import dataclasses
import json
import pathlib
import resource
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from piezojax import limits, simulate
from piezojax.config.simulation import parse_config
from piezojax.config.sweep import parse_sweep_config
from piezojax.sim.diagnostics import simulation_bytes
from piezojax.sim.settings import SimSettings
from piezojax.studies.sweep import run_sweep

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.toml"
GiB = 2**30


def short_text(t_end: float = 0.3) -> str:
    text = PAPER.read_text()
    for old, new in (
        ("t_end = 10.0", f"t_end = {t_end}"),
        ('method = "dopri5"', 'method = "euler"'),
    ):
        assert old in text
        text = text.replace(old, new)
    return text


def test_simulate_refuses_a_trajectory_that_cannot_fit(monkeypatch):
    config = parse_config(tomllib.loads(short_text()))
    # 1e6 steps of 19 signals: ~0.5 GB, more than the 80 % of 100 MB this test grants
    monkeypatch.setattr(limits, "available_memory", lambda: 100 * 2**20)
    long = config.settings.replace(t_end=1000.0)
    with pytest.raises(limits.TooLarge) as err:
        simulate(config.params, config.scenario, long)
    msg = str(err.value)
    need = f"needs about {limits.fmt_bytes(simulation_bytes(long, 8))} of memory"
    assert msg.startswith("'simulation.t_end' = 1000 s") and need in msg, msg
    assert "a one-draw sweep" in msg and "\n" not in msg
    # t_end = 1e9 (1e12 steps), which hung at 0 % CPU, is refused as fast on a 16 GiB machine
    monkeypatch.setattr(limits, "available_memory", lambda: 16 * GiB)
    with pytest.raises(limits.TooLarge, match="'simulation.t_end' = 1e\\+09 s"):
        simulate(config.params, config.scenario, config.settings.replace(t_end=1e9))


def test_simulation_estimate_bounds_the_trajectory():
    config = parse_config(tomllib.loads(short_text()))
    s = config.settings
    traj = simulate(config.params, config.scenario, s)
    held = sum(np.asarray(v).nbytes for v in traj.signals.values())
    # the estimate counts the saved signals three times (scan output, concatenation, the
    # stacked CSV table) plus the hoisted inputs: at least three times what is returned
    assert simulation_bytes(s, 8) >= 3 * held
    fewer = s.replace(save=("t", "e"))
    assert simulation_bytes(fewer, 8) < simulation_bytes(s, 8)
    # the same bytes per sample whatever the horizon (1001 and 1000001 samples)
    per = simulation_bytes(SimSettings(t_end=1.0), 8) // 1001
    assert simulation_bytes(SimSettings(t_end=1e3), 8) == 1_000_001 * per


def test_sweep_of_2_63_draws_is_refused_before_anything_is_allocated():
    config, spec = parse_sweep_config(tomllib.loads(short_text() + "\n[sweep]\ndraws = 4\n"))
    huge = dataclasses.replace(spec, draws=2**63 - 1)
    with pytest.raises(limits.TooLarge) as err:
        run_sweep(huge, config.params, config.scenario, config.settings, mesh=None)
    msg = str(err.value)
    assert "'sweep.draws' = 9223372036854775807" in msg and "--limit N" in msg, msg
    assert "scenarios fit" in msg


def test_memory_check_uses_the_fraction_and_names_the_remedy():
    limits.check_memory(0.79 * GiB, "x", "y", available=GiB)  # within 80 %
    with pytest.raises(limits.TooLarge) as err:
        limits.check_memory(0.81 * GiB, "'a.b' = 3", "use fewer", available=GiB)
    msg = str(err.value)
    assert msg.startswith("'a.b' = 3 needs about 870 MB") and msg.endswith("; use fewer"), msg
    with pytest.raises(limits.TooLarge, match="more memory than can be counted"):
        limits.check_memory(float("inf"), "x", "y", available=GiB)


LIMITED = r"""
import contextlib, io, json, os, resource, sys
resource.setrlimit(resource.RLIMIT_AS, (int(sys.argv[1]), int(sys.argv[1])))
from piezojax import cli
out = {}
for name, argv in json.loads(sys.argv[2]).items():
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = cli.main(argv)
    out[name] = [rc, err.getvalue()]
print(json.dumps(out), flush=True)
os._exit(0)  # as the console script ends (cli.console): no teardown of JAX's backend, which
# once aborted here under the address-space cap after every case had answered
"""


def test_cli_refuses_sizes_that_would_exhaust_the_machine(tmp_path):
    base = short_text(1.0)
    sweep = base + "\n[sweep]\ndraws = 1000000000000\n"
    attack = base + "\n[attack]\nstarts = 2\niterations = 2\n"
    tune = (base + '\n[tune]\ngains = ["k1", "k2"]\niterations = 2\nbatch = 2\n'
            "[tune.sets]\ntrain = 4\nvalidation = 2\ntest = 2\n")  # fmt: skip
    cases = {  # name: (config text, key the message must name)
        "sweep_draws": (sweep, "'sweep.draws' = 1000000000000"),
        "simulate_1e6": (base.replace("t_end = 1.0", "t_end = 1e6"), "'simulation.t_end' = 1e+06"),
        "simulate_1e9": (base.replace("t_end = 1.0", "t_end = 1e9"), "'simulation.t_end' = 1e+09"),
        "attack_starts": (
            attack.replace("starts = 2", "starts = 1000000000000"),
            "'attack.starts' = 1000000000000",
        ),  # fmt: skip
        "tune_train": (
            tune.replace("train = 4", "train = 1000000000000"),
            "'tune.sets.train' = 1000000000000",
        ),  # fmt: skip
        "tune_iterations": (
            tune.replace("iterations = 2", "iterations = 1000000000000"),
            "'tune.iterations' = 1000000000000",
        ),  # fmt: skip
    }
    argv = {}
    for name, (text, _) in cases.items():
        cfg = tmp_path / f"{name}.toml"
        cfg.write_text(text)
        command = name.split("_")[0]
        argv[name] = [command, str(cfg), "--out", str(tmp_path / f"out_{name}")]
        if command in ("sweep", "attack", "tune"):
            argv[name].append("--no-progress")
    # an 8 GiB address space: JAX starts in it, and every case must be refused inside it
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    cap = 8 * GiB if hard == resource.RLIM_INFINITY else min(8 * GiB, hard)
    proc = subprocess.run([sys.executable, "-c", LIMITED, str(cap), json.dumps(argv)],
                          capture_output=True, text=True, timeout=240)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    for name, (_, key) in cases.items():
        rc, err = got[name]
        lines = err.strip().splitlines()
        assert rc == 2 and len(lines) == 1, (name, rc, err[-2000:])
        assert lines[0].startswith("piezojax: error: ") and key in lines[0], (name, lines[0])
        assert "memory" in lines[0] and "; use " in lines[0], (name, lines[0])
        assert not (tmp_path / f"out_{name}").exists(), name
