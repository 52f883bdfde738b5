"""Issue 5, result 2: a 2-D map of the probability of holding the barrier |e| < l over the
letter's disturbance gain G x the true object stiffness k_ob (configs/sweep_map_gain_kob.toml:
8 x 8 cells, 64 random plants each with the other parameters within +-10 %), and a second,
deterministic map over G x the initial error e(0) (nominal plant; the letter assumes only
e(0) in (-l, l), Assumption 4).

    python experiments/sweep_map.py --out results/sweep_map [--draws 64]

Writes DIR/map_gain_kob.{json,png}, DIR/map_gain_e0.{json,png} and prints markdown tables.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import tomllib

import jax

jax.config.update("jax_enable_x64", True)
from piezojax._xla.flags import use_small_loops  # noqa: E402

use_small_loops()  # XLA:CPU's one-kernel loops, before the first computation (xla_flags)

import numpy as np  # noqa: E402

from piezojax.config.sweep import parse_sweep_config  # noqa: E402
from piezojax.io import write_json  # noqa: E402
from piezojax.plots.sweep import plot_probability_map  # noqa: E402
from piezojax.studies.sweep import (  # noqa: E402
    SweepSpec,
    probability_map,
    run_sweep,
    summarize,
)

ROOT = pathlib.Path(__file__).resolve().parents[1]


def table(p, axes) -> str:
    (n0, v0), (n1, v1) = axes
    lines = [f"| {n0} \\ {n1} | " + " | ".join(f"{v:.3g}" for v in v1) + " |",
             "|---" * (len(v1) + 1) + "|"]  # fmt: skip
    for i, v in enumerate(v0):
        lines.append(f"| {v:.3g} | " + " | ".join(f"{x:.2f}" for x in p[i]) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--draws", type=int, default=None, help="random plants per cell")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    raw = tomllib.loads((ROOT / "configs" / "sweep_map_gain_kob.toml").read_text())
    cfg, spec = parse_sweep_config(raw)
    if args.draws:
        spec = dataclasses.replace(spec, draws=args.draws)
    maps = [("map_gain_kob", spec)]
    # G x e(0): f(0) = f_ref(0) + e(0) = 2 + e(0), deterministic (nominal plant)
    e0 = np.round(np.linspace(-0.6, 0.6, 13), 3)
    maps.append(("map_gain_e0", SweepSpec(axes=(("disturbance.gain", (0.0, 1.0, 2.0, 3.0, 4.0)),
                                                ("initial.f", tuple(2.0 + e0))), draws=1)))  # fmt: skip
    for name, sp in maps:
        res = run_sweep(sp, cfg.params, cfg.scenario, cfg.settings)
        p = probability_map(res)
        s = summarize(res)
        title = f"P(|e| < l held), {sp.draws} draw(s) per cell"
        plot_probability_map(p, sp.axes, args.out / f"{name}.png", title=title)
        write_json(args.out / f"{name}.json", dict(p=p, axes=[list(a) for a in sp.axes],
                                                   summary=s))  # fmt: skip
        print(
            f"### {name}: {sp.n_scenarios} scenarios in {res.wall_time_s:.1f} s "
            f"(+{res.compile_time_s:.1f} s compile), {res.throughput:.0f} scenario-s/s\n"
        )
        print(table(p, sp.axes) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
