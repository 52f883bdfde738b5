"""Issue 5, result 4: sharded sweeps equal single-device sweeps, and the throughput of a
1e5-scenario sweep.

Part 1 (identity): in a subprocess with XLA_FLAGS=--xla_force_host_platform_device_count=4 set
before JAX is imported, the same sweep (configs/sweep_families.toml's mixed families, float64,
10 s) runs on 1 device, on a Mesh over 2 and over 4 CPU devices; we compare every metric.
Part 2 (throughput): configs/sweep_throughput.toml (1e5 scenarios of 10 s, float32) on this
process's devices, with the peak resident memory of the process.

    python experiments/sweep_scaling.py --out results/sweep_scaling [--n 100000] [--n-identity 256]

Writes DIR/scaling.json and prints markdown tables.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import subprocess
import sys
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]

IDENTITY = r"""
import os, sys, json, dataclasses, tomllib
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from piezojax.config.sweep import parse_sweep_config
from piezojax.studies.sweep import run_sweep, batch_mesh, METRIC_NAMES
raw = tomllib.loads(open(sys.argv[1]).read())
cfg, spec = parse_sweep_config(raw)
spec = dataclasses.replace(spec, draws=int(sys.argv[2]), chunk=int(sys.argv[2]))
out = {}
ref = None
for n in (1, 2, 4):
    mesh = None if n == 1 else batch_mesh(jax.devices()[:n])
    r = run_sweep(spec, cfg.params, cfg.scenario, cfg.settings, mesh=mesh)
    cols = {k: np.asarray(r.columns[k], float) for k in METRIC_NAMES}
    if ref is None:
        ref = cols
        one_held = r.columns["barrier_held"]
    diff = max(float(np.max(np.abs(np.where(np.isfinite(ref[k]) & np.isfinite(cols[k]),
                                            ref[k] - cols[k], 0.0)))) for k in METRIC_NAMES)
    scale = {k: np.max(np.abs(np.where(np.isfinite(ref[k]), ref[k], 0.0))) for k in METRIC_NAMES}
    rel = max(float(np.max(np.abs(np.where(np.isfinite(ref[k]) & np.isfinite(cols[k]),
                                           ref[k] - cols[k], 0.0)))) / max(scale[k], 1e-300)
              for k in METRIC_NAMES)
    held_same = bool(np.array_equal(r.columns["barrier_held"], one_held)) if n > 1 else True
    exact = all(np.array_equal(ref[k], cols[k], equal_nan=True) for k in METRIC_NAMES)
    out[n] = dict(devices=r.n_devices, wall_s=r.wall_time_s, compile_s=r.compile_time_s,
                  throughput=r.throughput, max_abs_diff=diff, max_rel_diff=rel,
                  same_barrier_outcomes=held_same, bitwise_equal=exact,
                  p_held=float(np.mean(r.columns["barrier_held"] & r.columns["finite"])))
print(json.dumps(out))
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--n", type=int, default=100_000, help="scenarios of the throughput sweep")
    ap.add_argument("--n-identity", type=int, default=256)
    ap.add_argument("--skip-identity", action="store_true")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    result = {}
    if not args.skip_identity:
        env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
        proc = subprocess.run(
            [sys.executable, "-c", IDENTITY, str(ROOT / "configs" / "sweep_families.toml"),
             str(args.n_identity)], env=env, capture_output=True, text=True, check=True,
        )  # fmt: skip
        ident = json.loads(proc.stdout.strip().splitlines()[-1])
        result["identity"] = dict(n_scenarios=args.n_identity, runs=ident)
        print(
            f"### identity: {args.n_identity} scenarios (mixed families, float64, 10 s), "
            "4 forced CPU devices on 2 cores\n"
        )
        print(
            "| devices | max abs difference vs 1 device | max difference / metric's scale | "
            "same barrier outcomes | bitwise equal | P(held) | scenario-s/s | compile [s] |"
        )
        print("|---|---|---|---|---|---|---|---|")
        for n, r in ident.items():
            print(f"| {n} | {r['max_abs_diff']:.3g} | {r['max_rel_diff']:.3g} | "
                  f"{r['same_barrier_outcomes']} | {r['bitwise_equal']} | {r['p_held']:.4f} | "
                  f"{r['throughput']:.0f} | {r['compile_s']:.1f} |")  # fmt: skip
        print()

    # throughput, float32 (the library never enables float64; this script does not either)
    import jax

    from piezojax._xla.flags import use_small_loops
    from piezojax.config.sweep import parse_sweep_config
    from piezojax.io import write_json
    from piezojax.studies.sweep import run_sweep, summarize

    use_small_loops()  # XLA:CPU's one-kernel loops, before the first computation (xla_flags)

    raw = tomllib.loads((ROOT / "configs" / "sweep_throughput.toml").read_text())
    cfg, spec = parse_sweep_config(raw)
    res = run_sweep(spec, cfg.params, cfg.scenario, cfg.settings, limit=args.n, progress=True)
    s = summarize(res)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # MiB (Linux: KiB)
    o = s["overall"]
    result["throughput"] = dict(
        n_scenarios=int(res.columns["index"].size), t_end=res.t_end, dtype=cfg.dtype,
        method=cfg.settings.method, dt=cfg.settings.dt, devices=res.n_devices,
        chunk=res.chunk, wall_s=res.wall_time_s, compile_s=res.compile_time_s,
        scenario_seconds_per_second=res.throughput,
        scenario_steps_per_second=res.throughput / cfg.settings.dt, peak_rss_mib=rss,
        p_held=o["p_barrier_held"], p_held_95ci=o["p_barrier_held_95ci"],
        max_abs_e=o["max_abs_e"], n_nonfinite=o["n_nonfinite"], jax_version=jax.__version__,
    )  # fmt: skip
    t = result["throughput"]
    print(
        f"### throughput: {t['n_scenarios']} scenarios x {t['t_end']:g} s, {t['dtype']}, "
        f"{t['method']} dt = {t['dt']:g} s, {t['devices']} device(s), chunk {t['chunk']}\n"
    )
    print("| wall [s] | compile [s] | scenario-s/s | scenario-steps/s | peak RSS [MiB] | P(held) |")
    print("|---|---|---|---|---|---|")
    print(
        f"| {t['wall_s']:.1f} | {t['compile_s']:.1f} | {t['scenario_seconds_per_second']:.0f} |"
        f" {t['scenario_steps_per_second']:.3g} | {t['peak_rss_mib']:.0f} | {t['p_held']:.4f} |"
    )
    write_json(args.out / "scaling.json", result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
