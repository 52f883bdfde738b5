"""Does tuning for the average scenario cost worst-case robustness? The worst-case disturbance
search of configs/attack_paper.toml (its [attack] section and 5 s horizon) on the tuning loop of
configs/tune_paper.toml (sampled mode, 1 kHz), once with the letter's gains and once with the
gains of a ``piezojax tune`` run (its ``tuned.toml``).

    python experiments/attack_tuned.py --tuned results/tune_paper/cli/tuned.toml \
        --out results/attack_tuned

Writes ``letter_gains.toml`` and ``tuned_gains.toml`` (the two attack configs) into DIR and runs
``experiments/attack_paper.py`` on them (its tables and ``attack_summary.json``).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import tomllib

import tomli_w

from piezojax.io import write_text

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
import attack_paper  # noqa: E402


def attack_config(simulate_raw: dict, attack_raw: dict) -> dict:
    """``simulate_raw``'s loop with ``attack_raw``'s [attack] section and horizon."""
    out = {k: v for k, v in simulate_raw.items() if k not in ("tune", "attack")}
    out["simulation"] = dict(out["simulation"], t_end=attack_raw["simulation"]["t_end"])
    out["attack"] = attack_raw["attack"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tuned", type=pathlib.Path, required=True, help="a tuned.toml")
    ap.add_argument("--out", type=pathlib.Path, required=True)
    args = ap.parse_args(argv)
    attack_raw = tomllib.loads((ROOT / "configs" / "attack_paper.toml").read_text())
    letter = tomllib.loads((ROOT / "configs" / "tune_paper.toml").read_text())
    tuned = tomllib.loads(args.tuned.read_text())
    paths = []
    for name, raw in (("letter_gains", letter), ("tuned_gains", tuned)):
        p = args.out / f"{name}.toml"
        text = f"# {name}: written by experiments/attack_tuned.py\n"
        write_text(p, text + tomli_w.dumps(attack_config(raw, attack_raw)))
        paths.append(str(p))
    return attack_paper.main(["--out", str(args.out), "--configs", *paths])


if __name__ == "__main__":
    raise SystemExit(main())
