"""README result 3: the measured piezo actuator (Chandra et al. 2023), displacement model.

Classical Bouc-Wen in the loop form of ``piezojax.id_models`` (k = d_p - A, a = A B, g = A Gamma,
B). Three fits, each scored by NRMSE on the held-out 7 <= t < 8 s:

- ``main`` (configs/fit_piezo.toml): fit window 3.5 <= t < 7 s, a quarter period after the
  voltage step at t = 3.257 s and its sensor ringing, initial state (rho0, q0) fitted;
- ``warmup``: the whole record t < 7 s from rest (h(0) = 0 after the zero-voltage lead-in, q0 = 0),
  the lead-in and the step excluded from the loss by a 3.5 s warm-up;
- ``no_lag``: as ``main`` with alpha2 fixed at 1e-4 s (phase lag 0.04 deg at 1 Hz): how much of
  the loop the fit explains by the first-order lag rather than by hysteresis (on a single 1 Hz
  sine the two are confounded, SPEC §7).

Then, for ``main``, where the symmetric classical loop misses the measured one: the residual by
branch (rising / falling voltage) and by |u|, the loop width at u = 0 and the spread of the
residual against the sensor noise floor (0.36 % NRMSE).

    python experiments/fit_piezo.py --out results/fit_piezo
"""

import argparse
import dataclasses
import math
import pathlib
import warnings

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
from piezojax._xla.flags import use_small_loops  # noqa: E402

use_small_loops()  # XLA:CPU's one-kernel loops, before the first computation (xla_flags)

from piezojax.config.fit import load_fit_config  # noqa: E402
from piezojax.identify.engine import fit  # noqa: E402
from piezojax.identify.model import ParamSpec  # noqa: E402
from piezojax.identify.models import displacement_physical  # noqa: E402
from piezojax.identify.simulate import predict  # noqa: E402
from piezojax.io import prepare_output_dir, write_json  # noqa: E402
from piezojax.plots.fit import plot_fit  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
T_TEST = 7.0
NOISE_FLOOR = 0.0036


def _fit(cfg, rec, t_start, specs, warmup):
    train = rec.window(t_start, T_TEST)
    opts = dataclasses.replace(cfg.options, progress=False, warmup=warmup)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = fit(cfg.model, [train], specs, opts)
    scored = rec.window(t_start, math.inf)
    y = predict(cfg.model, res.scalar_params(), scored)
    test = scored.t >= T_TEST
    e = y - scored.y
    nrmse_test = float(np.sqrt(np.mean(e[test] ** 2)) / np.std(scored.y[test]))
    return res, scored, y, nrmse_test, [str(w.message) for w in caught]


def _loop_diagnostics(rec, y):
    """Residual by branch and by |u| on the held-out second, loop width at u = 0."""
    e = y - rec.y
    du = np.gradient(rec.u, rec.t)
    test = rec.t >= T_TEST
    out = {}
    for name, sel in (("rising", test & (du > 0)), ("falling", test & (du < 0))):
        out[name] = dict(mean_residual_um=float(np.mean(e[sel])),
                         rms_residual_um=float(np.sqrt(np.mean(e[sel] ** 2))))  # fmt: skip
    bins = {}
    for lo, hi in ((0, 50), (50, 100), (100, 140), (140, 151)):
        sel = test & (np.abs(rec.u) >= lo) & (np.abs(rec.u) < hi)
        bins[f"{lo}-{hi} V"] = float(np.sqrt(np.mean(e[sel] ** 2)))
    out["rms_residual_by_abs_u_um"] = bins
    width = {}
    for name, yy in (("measured", rec.y), ("model", y)):
        zc = np.nonzero(test[:-1] & (np.diff(np.sign(rec.u)) != 0))[0]
        # displacement at the zero crossings: rising minus falling branch
        rise = [np.mean(yy[i - 2 : i + 3]) for i in zc if du[i] > 0]
        fall = [np.mean(yy[i - 2 : i + 3]) for i in zc if du[i] < 0]
        width[name] = float(np.mean(fall) - np.mean(rise)) if rise and fall else float("nan")
    out["loop_width_at_u0_um"] = width
    # smoothed residual (50 ms moving average): the model error without the sensor noise
    w = 250
    es = np.convolve(e, np.ones(w) / w, mode="same")
    sel = test & (np.arange(e.size) > w) & (np.arange(e.size) < e.size - w)
    out["rms_smoothed_residual_um"] = float(np.sqrt(np.mean(es[sel] ** 2)))
    out["rms_residual_um"] = float(np.sqrt(np.mean(e[test] ** 2)))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args()
    out = prepare_output_dir(args.out, force=args.force)
    cfg = load_fit_config(ROOT / "configs" / "fit_piezo.toml")
    d = cfg.data
    rec = cfg.record(window=False)
    fixed0 = dict(rho0=ParamSpec("rho0", 0.0, fixed=True), q0=ParamSpec("q0", 0.0, fixed=True))
    variants = {
        "main": (d.t_start, dict(cfg.specs), cfg.options.warmup),
        "warmup": (-math.inf, dict(cfg.specs, **fixed0), 3.5),
        "no_lag": (d.t_start, dict(cfg.specs, alpha2=ParamSpec("alpha2", 1e-4, fixed=True)),
                   cfg.options.warmup),
    }  # fmt: skip
    summary, rows = {}, []
    rows += ["| fit | window in the loss | initial state | free | converged (LM it.) | "
             "NRMSE train | NRMSE held out | wall time |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, (t0, specs, warmup) in variants.items():
        res, scored, y, nrmse_test, caught = _fit(cfg, rec, t0, specs, warmup)
        phys = displacement_physical(res.scalar_params(), u0=float(scored.u[0]))
        diag = _loop_diagnostics(scored, y)
        summary[name] = dict(fit=res.as_dict(), physical=phys, nrmse_train=res.nrmse,
                             nrmse_test=nrmse_test, diagnostics=diag, warnings=caught)  # fmt: skip
        lo = max(t0, 0.0) + warmup
        init = "fitted" if not specs["q0"].fixed else "rest (q0 = 0)"
        rows.append(f"| {name} | {lo:g} ≤ t < 7 s | {init} | {len(res.free_names)} | "
                    f"{'yes' if res.converged else '**no**'} ({res.iterations}) | "
                    f"{res.nrmse:.2%} | {nrmse_test:.2%} | {res.wall_time_s:.0f} s |")  # fmt: skip
        if name == "main":
            main_res, main_phys, main_diag = res, phys, diag
            plot_fit(scored.t, scored.u, scored.y, y, out, mask=scored.t < T_TEST,
                     title="piezo, classical Bouc-Wen, fit 3.5-7 s",
                     input_label="voltage [V]", output_label="displacement [µm]")  # fmt: skip
    p = main_res.scalar_params()
    rows += ["", "| parameter (main) | value | ± std error |", "|---|---|---|"]
    rows += [f"| {n} | {p[n]:.6g} | {main_res.std_errors[n]:.2g} |" for n in main_res.free_names]
    rows += ["", "| classical parameter (main) | value |", "|---|---|"]
    rows += [f"| {n} | {v:.6g} |" for n, v in main_phys.items()]
    dg = main_diag
    rows += ["", "| where the loop misses (main, held-out second) | value |", "|---|---|",
             f"| RMS residual / sensor noise std (0.05 µm) | {dg['rms_residual_um']:.3f} µm |",
             f"| RMS of the 50 ms-smoothed residual (model error without noise) | "
             f"{dg['rms_smoothed_residual_um']:.3f} µm |",
             f"| mean residual rising / falling branch | "
             f"{dg['rising']['mean_residual_um']:+.3f} / {dg['falling']['mean_residual_um']:+.3f} µm |",
             f"| loop width at u = 0, measured / model | {dg['loop_width_at_u0_um']['measured']:.3f}"
             f" / {dg['loop_width_at_u0_um']['model']:.3f} µm |"]  # fmt: skip
    rows += [f"| RMS residual at {k} | {v:.3f} µm |"
             for k, v in dg["rms_residual_by_abs_u_um"].items()]  # fmt: skip
    summary["noise_floor_nrmse"] = NOISE_FLOOR
    write_json(out / "fit_piezo.json", summary)
    table = "\n".join(rows)
    print(table)
    for name in variants:
        for w in summary[name]["warnings"]:
            print(f"warning ({name}):", w)
    (out / "fit_piezo.md").write_text(table + "\n")


if __name__ == "__main__":
    main()
