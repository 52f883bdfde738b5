"""README result 3: the measured piezo actuator (Chandra et al. 2023), displacement model.

Fit on t < 7 s (configs/fit_piezo.toml), report NRMSE on the held-out 7 <= t < 8 s, draw the
measured and fitted loop, and the residual by branch (rising / falling voltage) to show where the
symmetric classical Bouc-Wen loop misses the measured one.

    python experiments/fit_piezo.py --out results/fit_piezo
"""

import argparse
import dataclasses
import pathlib
import warnings

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from piezojax.fit_config import load_fit_config  # noqa: E402
from piezojax.fit_plots import plot_fit  # noqa: E402
from piezojax.identify import fit, predict  # noqa: E402
from piezojax.io import prepare_output_dir, write_json  # noqa: E402
from piezojax.records import load_record  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args()
    out = prepare_output_dir(args.out, force=args.force)
    cfg = load_fit_config(ROOT / "configs" / "fit_piezo.toml")
    d = cfg.data
    rec = load_record(d.file, time=d.time, input=d.input, output=d.output, units=d.units,
                      model_units=dict(time="s", input="V", output="um"))  # fmt: skip
    train = rec.window(-np.inf, 7.0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = fit(cfg.model, [train], cfg.specs, dataclasses.replace(cfg.options, progress=False))
    y = predict(cfg.model, res.scalar_params(), rec)
    test = rec.t >= 7.0
    e = y - rec.y
    nrmse_test = float(np.sqrt(np.mean(e[test] ** 2)) / np.std(rec.y[test]))
    on = rec.t >= 3.3
    du = np.gradient(rec.u, rec.t)
    branch = {}
    for name, sel in (("rising", on & (du > 0)), ("falling", on & (du < 0))):
        branch[name] = dict(mean_residual_um=float(np.mean(e[sel])),
                            rms_residual_um=float(np.sqrt(np.mean(e[sel] ** 2))))  # fmt: skip
    # loop width at u = 0 (measured vs model), from the last full cycle
    last = (rec.t >= 6.3) & (rec.t < 7.3)
    width = {}
    for name, yy in (("measured", rec.y), ("model", y)):
        zc = np.nonzero(np.diff(np.sign(rec.u[last])) != 0)[0]
        vals = [yy[last][i] for i in zc]
        width[name] = float(np.ptp(vals)) if len(vals) >= 2 else float("nan")
    summary = dict(fit=res.as_dict(), nrmse_train=res.nrmse, nrmse_test=nrmse_test,
                   rmse_test_um=float(np.sqrt(np.mean(e[test] ** 2))), branches=branch,
                   loop_width_at_u0_um=width, warnings=[str(w.message) for w in caught],
                   noise_floor_nrmse=0.0036)  # fmt: skip
    write_json(out / "fit_piezo.json", summary)
    plot_fit(rec.t, rec.u, rec.y, y, out, mask=rec.t < 7.0, title="piezo, fit t < 7 s",
             input_label="voltage [V]", output_label="displacement [µm]")  # fmt: skip
    p = res.scalar_params()
    rows = ["| quantity | value |", "|---|---|"]
    rows += [f"| {n} | {p[n]:.6g} ± {res.std_errors[n]:.2g} |" for n in res.free_names]
    rows += [f"| converged | {res.converged} ({res.message}, {res.iterations} LM iterations) |",
             f"| NRMSE train (t < 7 s) | {res.nrmse:.2%} |",
             f"| NRMSE held out (7 ≤ t < 8 s) | {nrmse_test:.2%} |",
             "| sensor noise floor | 0.36 % |",
             f"| mean residual rising / falling branch [µm] | {branch['rising']['mean_residual_um']:+.3f}"
             f" / {branch['falling']['mean_residual_um']:+.3f} |",
             f"| loop width at u = 0, measured / model [µm] | {width['measured']:.3f} / "
             f"{width['model']:.3f} |",
             f"| wall time | {res.wall_time_s:.1f} s |"]  # fmt: skip
    table = "\n".join(rows)
    print(table)
    for w in caught:
        print("warning:", w.message)
    (out / "fit_piezo.md").write_text(table + "\n")


if __name__ == "__main__":
    main()
