"""``piezojax sweep --distributed``: ``jax.distributed.initialize`` comes before anything starts
JAX's backend, and two processes on the loopback interface (JAX's CPU collectives, gloo) write
the sweep.csv of a one-process run. Every process is started here, on a free port, and ended in
bounded time."""

import json
import os
import pathlib
import socket
import subprocess
import sys
import time

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.toml"


def sweep_text(draws: int = 5) -> str:
    """configs/paper.toml for 1 s with rk4 (a small compile), plus a random sweep of ``draws``
    scenarios: an odd number, so that two devices get a padded chunk."""
    text = PAPER.read_text()
    for old, new in (("t_end = 10.0", "t_end = 1.0"), ('method = "dopri5"', 'method = "rk4"')):
        assert old in text
        text = text.replace(old, new)
    return text + (
        f"\n[sweep]\nseed = 2\ndraws = {draws}\n[sweep.scenarios]\nnoise_std = 0.01\n"
        'initial_error = 0.5\n[sweep.scenarios.disturbance]\nfamily = "paper"\n'
        "gain = [0.5, 3.0]\n[sweep.scenarios.plant]\nuncertainty = 0.2\n"
    )


PROBE = r"""
import sys
from jax._src import xla_bridge
from piezojax import cli
from piezojax.cli import sweep as cli_sweep

def probe(args):  # stands in for jax.distributed.initialize: was the backend started before?
    print("backend started before initialize:", bool(xla_bridge.backends_are_initialized()))
    sys.exit(0)

cli_sweep._initialize_distributed = probe
sys.exit(cli.main(["sweep", sys.argv[1], "--out", sys.argv[2], "--distributed"]))
"""


def test_initialize_comes_before_the_backend_starts(tmp_path):
    cfg = tmp_path / "sweep.toml"
    cfg.write_text(sweep_text())
    proc = subprocess.run([sys.executable, "-c", PROBE, str(cfg), str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "backend started before initialize: False" in proc.stdout, proc.stdout


def test_bad_distributed_arguments_are_one_line(tmp_path, capsys):
    from piezojax.cli.app import main

    cfg = tmp_path / "sweep.toml"
    cfg.write_text(sweep_text())
    for extra, needle in (
        (["--num-processes", "2"], "need --distributed"),
        (["--distributed", "--num-processes", "0"], "--num-processes must be >= 1, got 0"),
        (
            ["--distributed", "--num-processes", "2", "--process-id", "2"],
            "--process-id must be in 0..1, got 2",
        ),  # fmt: skip
    ):
        rc = main(["sweep", str(cfg), "--out", str(tmp_path / "out"), *extra])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and needle in err[0], (extra, err)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _finish(procs: dict, deadline: float) -> dict:
    """Wait for every process until ``deadline`` (time.monotonic); kill the rest. Returns
    name -> (returncode, stdout, stderr); a killed process has returncode None."""
    out = {}
    try:
        for name, p in procs.items():
            try:
                so, se = p.communicate(timeout=max(deadline - time.monotonic(), 1.0))
                out[name] = (p.returncode, so, se)
            except subprocess.TimeoutExpired:
                p.kill()
                so, se = p.communicate()
                out[name] = (None, so, se)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.communicate()
    return out


@pytest.mark.slow
def test_two_processes_on_loopback_write_the_one_process_sweep(tmp_path):
    cfg = tmp_path / "sweep.toml"
    cfg.write_text(sweep_text())
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    cli = [sys.executable, "-m", "piezojax", "sweep", str(cfg), "--no-progress"]
    dist = ["--distributed", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2"]
    procs = {  # all three at once: the reference does not wait for the pair
        f"process {i}": subprocess.Popen([*cli, "--out", str(tmp_path / "dist"), *dist,
                                          "--process-id", str(i)], env=env, text=True,
                                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        for i in (0, 1)
    }  # fmt: skip
    procs["one process"] = subprocess.Popen([*cli, "--out", str(tmp_path / "one")], env=env,
                                            text=True, stdout=subprocess.PIPE,
                                            stderr=subprocess.PIPE)  # fmt: skip
    done = _finish(procs, time.monotonic() + 400)
    for name, (rc, so, se) in done.items():
        assert rc == 0, f"{name}: rc {rc}\n{so[-2000:]}\n{se[-3000:]}"
    assert "on 2 device(s)" in done["process 0"][1], done["process 0"][1]
    assert "on 1 device(s)" in done["one process"][1]
    summary = json.loads((tmp_path / "dist" / "summary.json").read_text())
    assert summary["run"]["n_processes"] == 2 and summary["run"]["n_scenarios"] == 5
    # to the printed precision (write_csv's 12 digits): the same text
    one = (tmp_path / "one" / "sweep.csv").read_text()
    two = (tmp_path / "dist" / "sweep.csv").read_text()
    assert len(one.splitlines()) == 6 and two == one
