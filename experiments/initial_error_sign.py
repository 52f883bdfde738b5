"""Why configs/tune_paper.toml draws e(0) below the reference: the letter's gains on the tuning
family with e(0) drawn on both sides, (-0.8 l, 0.8 l), counted by the sign of e(0).

With h(0) = 2 and the observer at 0, an initial error above the reference asks for v < 0,
where the plant's input gain a2 - a4 (A + B h - Gamma |h|) is negative for set 1 (SPEC §5's
algebraic-loop condition): the force rises while the law pushes down.

    python experiments/initial_error_sign.py --out results/initial_error_sign [--n 128]
"""

import argparse
import dataclasses
import pathlib

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
from piezojax._xla.flags import use_small_loops  # noqa: E402

use_small_loops()  # XLA:CPU's one-kernel loops, before the first computation (xla_flags)

from piezojax.config.tune import load_tune_config  # noqa: E402
from piezojax.io import prepare_output_dir, write_json  # noqa: E402
from piezojax.studies.tune import Tuner, draw_set  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/initial_error_sign")
    ap.add_argument("--n", type=int, default=128)
    args = ap.parse_args()
    config, spec, _ = load_tune_config(ROOT / "configs" / "tune_paper.toml")
    dist = dataclasses.replace(spec.distribution, initial_error=0.8)
    spec = dataclasses.replace(spec, distribution=dist, n_test=args.n)
    s = config.settings
    draws = draw_set(spec, "test", config.params, config.scenario, s.t_end)
    m = Tuner(spec, config.params, config.scenario, s).evaluate(
        spec.gains.inverse(config.params), draws
    )
    e0 = np.asarray(draws.scenario.f0) - float(config.scenario.reference.value(0.0))
    held = np.asarray(m["barrier_held"]) & np.asarray(m["finite"])
    a = config.params.model
    from piezojax.models.params import force_coefficients

    c = force_coefficients(a)
    gain_down = float(c.a2 - c.a4 * (c.A + c.B * 2.0 - c.Gamma * 2.0))
    rows = {}
    for name, sel in (("e(0) < 0", e0 < 0), ("e(0) > 0", e0 > 0)):
        rows[name] = dict(n=int(sel.sum()), held=int(held[sel].sum()))
        print(f"{name}: |e| < l held in {rows[name]['held']} of {rows[name]['n']}")
    print(f"input gain for v < 0 at h = 2 (set 1): a2 - a4 (A + 2B - 2 Gamma) = {gain_down:.4f}")
    out = prepare_output_dir(args.out, force=True)
    write_json(out / "initial_error_sign.json",
               dict(rows=rows, input_gain_v_negative_h2=gain_down, n=args.n))  # fmt: skip


if __name__ == "__main__":
    main()
