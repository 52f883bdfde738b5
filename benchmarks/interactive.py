r"""Benchmark: the commands a researcher reruns, end to end (issue "Interactive speed").

Measured in one run, each command a fresh process (``python -m piezojax``) as a user starts it,
float64, Dormand-Prince 5, dt = 1 ms, 10 s scenarios:

1. **Signals.** ``piezojax sweep`` of the paper family (``configs/sweep_throughput.toml`` at
   float64) and of the mixed family (``configs/sweep_families.toml``), ``--draws`` each: the
   scenario-seconds per second of the compute (``summary.json``'s
   ``scenario_seconds_per_second``, compile excluded) and their ratio, mixed / paper.
2. **Reruns.** With a persistent compilation cache in an empty directory made for it: the paper
   family sweep at 1000 draws and ``piezojax simulate configs/paper.toml``, each run twice (the
   first fills the cache, the second is the rerun a user sees), and once more with
   ``--no-compile-cache`` (the baseline: what every run cost before the cache). For each: the
   wall time of the process and ``run.timings`` (import, parse, compile, compute, write,
   figures) from its summary JSON, and whether the cache hit.

The targets of the issue are printed beside the numbers. Timings on a shared machine are noisy:
run it with nothing else running, and ``--repeats`` takes the best of several reruns.

Usage: ``python benchmarks/interactive.py --out DIR [--draws 1000] [--repeats 1]``; writes
``DIR/interactive.json`` and prints a markdown table.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import platform
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"

#: The issue's targets.
TARGETS = dict(ratio=2 / 3, sweep_rerun_s=6.0, compile_rerun_s=1.0, simulate_rerun_s=3.0)


def _config(tmp: pathlib.Path, name: str, draws: int) -> pathlib.Path:
    """A copy of ``configs/NAME`` at float64 with ``draws`` draws."""
    text = (CONFIGS / name).read_text()
    text = text.replace('dtype = "float32"', 'dtype = "float64"')
    lines = [f"draws = {draws}" if ln.strip().startswith("draws =") else ln
             for ln in text.splitlines()]  # fmt: skip
    path = tmp / f"{pathlib.Path(name).stem}_{draws}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _run(argv: list, out: pathlib.Path, summary: str, cache: pathlib.Path | None) -> dict:
    """One command in a fresh process: wall time [s], its summary's run block."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.pop("PIEZOJAX_NO_COMPILE_CACHE", None)
    if cache is not None:
        env["PIEZOJAX_COMPILE_CACHE_DIR"] = str(cache)
    else:
        argv = [*argv, "--no-compile-cache"]
    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "piezojax", *map(str, argv), "--out", str(out)],
                         env=env, capture_output=True, text=True)  # fmt: skip
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, argv))} failed:\n{res.stderr}")
    run = json.loads((out / summary).read_text())["run"]
    return dict(wall_s=wall, timings=run["timings"], cache_hit=run["compile_cache"]["hit"],
                run=run)  # fmt: skip


def _best(runs: list[dict]) -> dict:
    return min(runs, key=lambda r: r["wall_s"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, type=pathlib.Path)
    ap.add_argument("--draws", type=int, default=1000, help="scenarios per family (signals)")
    ap.add_argument("--repeats", type=int, default=1, help="reruns per command (best taken)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="piezojax-interactive-"))
    cache = tmp / "cache"
    try:
        res: dict = {}
        # 1. signals: both families, their compute only
        fam = {}
        for name, cfg in (("paper", "sweep_throughput.toml"), ("mixed", "sweep_families.toml")):
            path = _config(tmp, cfg, args.draws)
            r = _run(["sweep", path, "--no-progress", "--no-figures"], tmp / name,
                     "summary.json", cache / "signals")  # fmt: skip
            fam[name] = dict(scenario_seconds_per_second=r["run"]["scenario_seconds_per_second"],
                             wall_time_s=r["run"]["wall_time_s"], draws=args.draws)  # fmt: skip
        fam["ratio"] = (fam["mixed"]["scenario_seconds_per_second"]
                        / fam["paper"]["scenario_seconds_per_second"])  # fmt: skip
        res["signals"] = fam
        # 2. reruns
        commands = dict(
            sweep=(["sweep", _config(tmp, "sweep_throughput.toml", 1000), "--no-progress"],
                   "summary.json"),
            simulate=(["simulate", CONFIGS / "paper.toml"], "metrics.json"),
        )  # fmt: skip
        jax_version = None
        for name, (cmd, summary) in commands.items():
            cold = _run(cmd, tmp / f"{name}_cold", summary, cache / name)  # an empty cache
            jax_version = cold["run"].get("jax_version", jax_version)
            warm = _best([_run(cmd, tmp / f"{name}_warm", summary, cache / name)
                          for _ in range(args.repeats)])  # fmt: skip
            off = _run(cmd, tmp / f"{name}_off", summary, None)
            res[name] = {k: {kk: vv for kk, vv in v.items() if kk != "run"}
                         for k, v in (("first", cold), ("rerun", warm), ("no_cache", off))}  # fmt: skip
        res["machine"] = dict(
            date=datetime.date.today().isoformat(), platform=platform.platform(),
            processor=_cpu(), cores=os.cpu_count(), python=platform.python_version(),
            jax=jax_version,
        )  # fmt: skip
        res["targets"] = TARGETS
        (args.out / "interactive.json").write_text(json.dumps(res, indent=2) + "\n")
        print(_table(res))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


def _cpu() -> str:
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _table(res: dict) -> str:
    s, sw, si = res["signals"], res["sweep"], res["simulate"]
    rows = [
        "| | measured | target |",
        "|---|---|---|",
        f"| paper family, scenario-s/s ({s['paper']['draws']} draws, compute) | "
        f"{s['paper']['scenario_seconds_per_second']:.0f} | |",
        f"| mixed family, scenario-s/s | {s['mixed']['scenario_seconds_per_second']:.0f} | |",
        f"| mixed / paper | {s['ratio']:.2f} | ≥ {TARGETS['ratio']:.2f} |",
        f"| `piezojax sweep`, 1000 paper-family scenarios: first run / rerun / no cache [s] | "
        f"{sw['first']['wall_s']:.1f} / {sw['rerun']['wall_s']:.1f} / "
        f"{sw['no_cache']['wall_s']:.1f} | rerun ≤ {TARGETS['sweep_rerun_s']:g} |",
        f"| its compile time: first / rerun / no cache [s] | "
        f"{sw['first']['timings']['compile']:.2f} / {sw['rerun']['timings']['compile']:.2f} / "
        f"{sw['no_cache']['timings']['compile']:.2f} | rerun ≤ {TARGETS['compile_rerun_s']:g} |",
        f"| `piezojax simulate configs/paper.toml`: first / rerun / no cache [s] | "
        f"{si['first']['wall_s']:.1f} / {si['rerun']['wall_s']:.1f} / "
        f"{si['no_cache']['wall_s']:.1f} | rerun ≤ {TARGETS['simulate_rerun_s']:g} |",
        f"| its compile time: first / rerun / no cache [s] | "
        f"{si['first']['timings']['compile']:.2f} / {si['rerun']['timings']['compile']:.2f} / "
        f"{si['no_cache']['timings']['compile']:.2f} | |",
        "",
        "| rerun, run.timings [s] | import | parse | compile | compute | write | figures | total |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in ("sweep", "simulate"):
        t = res[name]["rerun"]["timings"]
        rows.append(f"| {name} | " + " | ".join(f"{t[k]:.2f}" for k in (
            "import", "parse", "compile", "compute", "write", "figures", "total")) + " |")  # fmt: skip
    return "\n".join(rows)


if __name__ == "__main__":
    raise SystemExit(main())
