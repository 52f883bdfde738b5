"""Issue 5, result 3: the worst-case disturbance search on the letter's loop, with the
random-search comparison at the same number of simulations.

Runs ``piezojax attack`` on each config (default configs/attack_paper.toml; pass a tuned
controller's config with the same [attack] section to compare gains) into DIR/<config stem>/ and
prints a markdown table of the bisection (every bound tried, by each method) and the thresholds.

    python experiments/attack_paper.py --out results/attack [--configs A.toml B.toml]
"""

from __future__ import annotations

import argparse
import json
import pathlib

from piezojax import cli
from piezojax.io import write_json  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--configs", type=pathlib.Path, nargs="+",
                    default=[ROOT / "configs" / "attack_paper.toml"])  # fmt: skip
    args = ap.parse_args(argv)
    summary = {}
    for config in args.configs:
        out = args.out / config.stem
        rc = cli.main(["attack", str(config), "--out", str(out), "--force", "--no-progress"])
        if rc:
            return rc
        s = json.loads((out / "attack.json").read_text())
        summary[config.stem] = s
        print(f"\n### {config.stem}: bisection on the bound D (max|δ'| <= "
              f"{s['spec']['rate_per_bound']:g} D), {s['spec']['starts']} starts x "
              f"{s['spec']['iterations']} iterations per bound\n")  # fmt: skip
        print("| method | D [mN/s] | best max\\|e\\|/l | broken | simulations | wall [s] |")
        print("|---|---|---|---|---|---|")
        for method in ("attack", "random_search"):
            res = s[method]
            if res is None:
                continue
            for r in res["history"]:
                print(
                    f"| {method} | {r['bound']:.4g} | {r['best_ratio']:.4g} | {r['broken']} | "
                    f"{r['simulations']} | {r['wall_time_s']:.1f} |"
                )
        print(
            "\n| method | smallest breaking D found [mN/s] | largest D that held [mN/s] | "
            "simulations in total |"
        )
        print("|---|---|---|---|")
        for method in ("attack", "random_search"):
            res = s[method]
            if res is not None:
                print(
                    f"| {method} | {res['threshold']} | {res['held_below']:.4g} | "
                    f"{res['simulations']} |"
                )
    write_json(args.out / "attack_summary.json", summary)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
