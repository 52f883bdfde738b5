"""Issue 5, result 1: the letter's four parameter sets, then +-10/20/30 % uniform uncertainty on
all physical parameters of the true plant (observer and controller keep the nominal set-1
model), with the letter's gains, at the letter's disturbance gain G = 1 and 3.

For every cell: the probability that |e| < l held over the whole 10 s (with a 95 % Wilson
interval), quantiles of max|e| and of iae, and the fraction of plants with B <= |Gamma|.

    python experiments/sweep_robustness.py --out results/sweep_robustness [--draws 2000]

Writes DIR/robustness.json and prints a markdown table.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
from piezojax._xla.flags import use_small_loops  # noqa: E402

use_small_loops()  # XLA:CPU's one-kernel loops, before the first computation (xla_flags)

from piezojax.config.simulation import load_config  # noqa: E402
from piezojax.io import write_json  # noqa: E402
from piezojax.studies.scenarios import PlantUncertainty, ScenarioDistribution  # noqa: E402
from piezojax.studies.sweep import SweepSpec, run_sweep, summarize  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]


def row(label, model, s):
    o = s["overall"] if "overall" in s else s
    lo, hi = o["p_barrier_held_95ci"]
    q, late, iae = o["max_abs_e"], o["max_abs_e_after_1s"], o["iae"]
    return dict(label=label, model=model, n=o["n"], p_held=o["p_barrier_held"], ci=(lo, hi),
                max_e_q50=q["q50"], max_e_q90=q["q90"], max_e_q99=q["q99"], max_e_max=q["max"],
                late_q50=late["q50"], late_q90=late["q90"], late_q99=late["q99"],
                late_max=late["max"],
                iae_q50=iae["q50"], iae_q99=iae["q99"], p_lemma5_violated=o["p_lemma5_violated"],
                n_nonfinite=o["n_nonfinite"])  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--draws", type=int, default=2000, help="random plants per cell")
    ap.add_argument("--config", type=pathlib.Path, default=ROOT / "configs" / "paper.toml")
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    p, sc, st = cfg.params, cfg.scenario, cfg.settings
    gains = ("disturbance.gain", (1.0, 3.0))
    rows, t0 = [], time.perf_counter()

    # the four sets, deterministic: plant = model = set (Figure 7), and plant = set, model = set 1
    for name, model in (("params.set", "same set"), ("plant.set", "set 1")):
        spec = SweepSpec(axes=((name, (1, 2, 3, 4)), gains), draws=1)
        s = summarize(run_sweep(spec, p, sc, st))
        for c in s["cells"]:
            g = c["grid"]
            rows.append(dict(row(f"set {int(g[name])}, G = {g['disturbance.gain']:g}", model, c)))
    # +-x % around set 1, model nominal
    for rel in (0.1, 0.2, 0.3):
        dist = ScenarioDistribution(plant=PlantUncertainty(rel))
        spec = SweepSpec(dist, axes=(gains,), draws=args.draws, seed=0)
        res = run_sweep(spec, p, sc, st)
        s = summarize(res)
        for c in s["cells"]:
            rows.append(row(f"±{rel * 100:.0f} %, G = {c['grid']['disturbance.gain']:g}",
                            "set 1 (nominal)", c))  # fmt: skip
        print(f"±{rel:.0%}: {res.spec.n_scenarios} scenarios in {res.wall_time_s:.1f} s "
              f"(+{res.compile_time_s:.1f} s compile), {res.throughput:.0f} scenario-s/s",
              file=sys.stderr)  # fmt: skip
    wall = time.perf_counter() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "robustness.json",
               dict(rows=rows, draws=args.draws, wall_time_s=wall, config=str(args.config),
                    settings=dataclasses.asdict(st), devices=len(jax.devices())))  # fmt: skip
    print(
        "| true plant | model | n | P(\\|e\\| < l held) [95 % CI] | max\\|e\\| q50 / q99 / max [mN] "
        "| max\\|e\\| after 1 s q50 / q90 / q99 / max [mN] | iae q50 / q99 [mN·s] | non-finite |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['label']} | {r['model']} | {r['n']} | {r['p_held']:.4f} "
              f"[{r['ci'][0]:.3f}, {r['ci'][1]:.3f}] | {r['max_e_q50']:.3g} / "
              f"{r['max_e_q99']:.3g} / {r['max_e_max']:.3g} | {r['late_q50']:.3g} / "
              f"{r['late_q90']:.3g} / {r['late_q99']:.3g} / {r['late_max']:.3g} | "
              f"{r['iae_q50']:.3g} / {r['iae_q99']:.3g} | {r['n_nonfinite']} |")  # fmt: skip
    print(
        f"\n{wall:.0f} s wall on {len(jax.devices())} device(s); {args.draws} random plants "
        "per uncertainty cell"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
