"""Issue 5, sensor delay: the probability that |e| < l held over the letter's 10 s run (paper
mode, dt = 1 ms, so one sample period = 1 ms) for sensor delays of 0, 1, 2, 5, 10, 20 ms, with
+-10 % uniform uncertainty on every physical parameter of the true plant (observer and controller
keep the nominal set-1 model), the letter's gains and disturbance gain G = 1.

    python experiments/sweep_delay.py --out results/sweep_delay [--draws 200]

Writes DIR/delay.json and prints a markdown table.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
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
DELAYS_MS = (0, 1, 2, 5, 10, 20)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--draws", type=int, default=200, help="random plants per delay")
    ap.add_argument("--config", type=pathlib.Path, default=ROOT / "configs" / "paper.toml")
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    st = cfg.settings
    delays = tuple(d * 1e-3 / st.period for d in DELAYS_MS)  # in sample periods
    dist = ScenarioDistribution(plant=PlantUncertainty(0.1))
    spec = SweepSpec(dist, axes=(("sensor.delay", delays),), draws=args.draws, seed=0)
    t0 = time.perf_counter()
    res = run_sweep(spec, cfg.params, cfg.scenario, st)
    s = summarize(res)
    rows = []
    for ms, c in zip(DELAYS_MS, s["cells"], strict=True):
        lo, hi = c["p_barrier_held_95ci"]
        rows.append(dict(delay_ms=ms, delay_samples=int(c["grid"]["sensor.delay"]), n=c["n"],
                         p_held=c["p_barrier_held"], ci=(lo, hi),
                         max_e_q50=c["max_abs_e_after_1s"]["q50"],
                         max_e_q99=c["max_abs_e_after_1s"]["q99"],
                         n_nonfinite=c["n_nonfinite"]))  # fmt: skip
    wall = time.perf_counter() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "delay.json",
               dict(rows=rows, draws=args.draws, wall_time_s=wall, config=str(args.config),
                    settings=dataclasses.asdict(st), devices=len(jax.devices())))  # fmt: skip
    print(
        f"| delay [ms] | P(\\|e\\| < l held) (95 % CI), n = {args.draws} | "
        "max\\|e\\| after 1 s: median / q99 [mN] | non-finite |"
    )
    print("|---:|---|---|---:|")
    for r in rows:
        med, q99 = r["max_e_q50"], r["max_e_q99"]
        fmt = lambda x: "n/a" if x is None else f"{x:.3g}"  # noqa: E731
        print(
            f"| {r['delay_ms']} | {r['p_held']:.3f} ({r['ci'][0]:.3f}-{r['ci'][1]:.3f}) | "
            f"{fmt(med)} / {fmt(q99)} | {r['n_nonfinite']} |"
        )
    print(
        f"\n{res.spec.n_scenarios} scenarios in {wall:.1f} s "
        f"(compile {res.compile_time_s:.1f} s) on {len(jax.devices())} CPU device(s)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
