"""README result 5: models beyond classical Bouc-Wen on the measured piezo actuator (issue 6).

Fits every model of ``configs/compare_piezo.toml`` (classical Bouc-Wen, generalized exponent n,
asymmetric k2 u^2, creep in series, a second pole, Prandtl-Ishlinskii, and the sparse-regression
form of Chandra et al. refitted on the same split) on 3.5 <= t < 7 s of the shared record, scores
each on the held-out 7 <= t < 8 s, and writes the table (compare.md/.csv/.json) and the figure
of measured vs fitted loops (loops.png). The data are read from ../shared/data, never copied.

    python experiments/compare_piezo.py --out results/compare_piezo
"""

import argparse
import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)
from piezojax._xla.flags import use_small_loops  # noqa: E402

use_small_loops()  # XLA:CPU's one-kernel loops, before the first computation (xla_flags)

from piezojax.config.compare import load_compare_config  # noqa: E402
from piezojax.identify.compare import compare_models, save_comparison, table_markdown  # noqa: E402
from piezojax.io import prepare_output_dir  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
NOISE_FLOOR = 0.0036
SPARSE_PUBLISHED = 0.0072


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--force", action="store_true")
    ap.add_argument("--config", type=pathlib.Path, default=ROOT / "configs" / "compare_piezo.toml")
    args = ap.parse_args()
    spec = load_compare_config([args.config])
    out = prepare_output_dir(args.out, force=args.force)
    result = compare_models(spec, log=lambda m: print(m, file=sys.stderr, flush=True))
    extra = dict(noise_floor_nrmse=NOISE_FLOOR, sparse_regression_published_nrmse=SPARSE_PUBLISHED,
                 compare_config=str(args.config))  # fmt: skip
    save_comparison(result, out, extra)
    print(table_markdown(result))
    best = next(r for r in result["rows"] if r["label"] == result["best"])
    print(
        f"lowest held-out NRMSE: {best['label']} ({best['model']}), {best['nrmse_test']:.3%} "
        f"(noise floor ~{NOISE_FLOOR:.2%}; published sparse regression {SPARSE_PUBLISHED:.2%})"
    )
    for r in result["rows"]:
        for w in r["warnings"]:
            print(f"warning ({r['label']}): {w}")
        if r["physical"]:
            print(f"physical ({r['label']}):", {k: v for k, v in r["physical"].items()})
    print(f"wrote compare.json, compare.csv, compare.md, loops.png to {out}")


if __name__ == "__main__":
    main()
