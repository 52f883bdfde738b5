"""README result 2: the Bouc-Wen benchmark (Noël & Schoukens).

Fit m, c, k, A, B, Gamma (and the initial state) on periods 1-2 of the training multisine
(configs/fit_boucwen_benchmark.toml, generic start). Because all five periods are identical,
held-out error is measured as SPEC §7 asks: the RMSE between the fitted model's and the
true-parameter model's free runs (a) on the training input's periods 3-5 and (b) on an
independent random-phase multisine (5-150 Hz, 50 N RMS, 8192 samples, two periods simulated,
the second scored). Also: the measured-data RMSE on periods 3-5 of both the fitted and the
true model (the noise floor, about 7.4e-6 m).

The same fit with ``scipy.optimize.least_squares`` (result 4, cold and warm timings) is
experiments/fit_vs_scipy.py.

    python experiments/fit_boucwen_benchmark.py --out results/fit_boucwen_benchmark
"""

import argparse
import dataclasses
import pathlib

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
from piezojax._xla.flags import use_small_loops  # noqa: E402

use_small_loops()  # XLA:CPU's one-kernel loops, before the first computation (xla_flags)

from piezojax.config.fit import load_fit_config  # noqa: E402
from piezojax.identify.engine import fit  # noqa: E402
from piezojax.identify.records import Record  # noqa: E402
from piezojax.identify.simulate import predict  # noqa: E402
from piezojax.io import prepare_output_dir, write_json  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
TRUE = dict(m=2.0, c=10.0, k=5e4, A=5e4, B=800.0, Gamma=-1100.0, y0=0.0, yd0=0.0, z0=0.0)
P = 8192
PUBLISHED = [("best state-space neural models", 7.5e-6), ("dynoNet", 4.5e-5),
             ("NFIR local model network", 1.6e-4)]  # fmt: skip


def multisine(n, fs, seed, f_lo=5.0, f_hi=150.0, rms=50.0):
    rng = np.random.default_rng(seed)
    k = np.arange(1, n // 2)
    f = k * fs / n
    spec = np.zeros(n // 2 + 1, complex)
    band = (f >= f_lo) & (f <= f_hi)
    spec[k[band]] = np.exp(1j * rng.uniform(0, 2 * np.pi, band.sum()))
    u = np.fft.irfft(spec, n)
    return u * rms / np.std(u)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args()
    out = prepare_output_dir(args.out, force=args.force)
    cfg = load_fit_config(ROOT / "configs" / "fit_boucwen_benchmark.toml")
    d = cfg.data
    full = cfg.record(window=False)
    train = full.window(d.t_start, d.t_end)
    opts = dataclasses.replace(cfg.options, progress=False)
    sim = dict(method=opts.method, substeps=opts.substeps, sampling=opts.sampling)
    res = fit(cfg.model, [train], cfg.specs, opts)
    p = res.scalar_params()

    # (a) periods 3-5 of the training input; both models start from the fitted state at t = 0
    y_fit = predict(cfg.model, p, full, **sim)
    y_true = predict(cfg.model, dict(TRUE, y0=p["y0"], yd0=p["yd0"], z0=p["z0"]), full, **sim)
    held = np.arange(full.t.size) >= 2 * P
    rms = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    a_model = rms(y_fit[held] - y_true[held])
    a_meas_fit = rms(y_fit[held] - full.y[held])
    a_meas_true = rms(y_true[held] - full.y[held])
    # (b) an independent multisine, two periods from rest, the second scored
    u = np.tile(multisine(P, 750.0, seed=2024), 2)
    t = np.arange(u.size) / 750.0
    rest = dict(y0=0.0, yd0=0.0, z0=0.0)
    yb_fit = predict(cfg.model, dict(p, **rest), Record(t, u), **sim)
    yb_true = predict(cfg.model, dict(TRUE), Record(t, u), **sim)
    b_model = rms(yb_fit[P:] - yb_true[P:])
    # the discretisation's own floor: RK4 at 3 kHz against RK4 at 15 kHz, true parameters
    yb_fine = predict(cfg.model, dict(TRUE), Record(t, u), method="rk4", substeps=20,
                      sampling="fourier")  # fmt: skip
    b_floor = rms(yb_true[P:] - yb_fine[P:])

    summary = dict(fit=res.as_dict(), wall_time_s=res.wall_time_s,
                   heldout_periods_3_5=dict(rmse_fit_vs_true=a_model, rmse_fit_vs_measured=a_meas_fit,
                                            rmse_true_vs_measured=a_meas_true),
                   independent_multisine=dict(rmse_fit_vs_true=b_model,
                                              rmse_rk4_3kHz_vs_15kHz=b_floor),
                   published=dict(PUBLISHED))  # fmt: skip
    rel = {n: (p[n] - TRUE[n]) / TRUE[n] for n in ("m", "c", "k", "A", "B", "Gamma")}
    lines = ["| parameter | true | fitted | ± std error | rel. error |", "|---|---|---|---|---|"]
    lines += [f"| {n} | {TRUE[n]:g} | {p[n]:.6g} | {res.std_errors[n]:.2g} | {rel[n]:+.1e} |"
              for n in rel]  # fmt: skip
    lines += [
        "",
        "| free-run RMSE [m] | value |",
        "|---|---|",
        f"| fitted vs true model, training input periods 3-5 | {a_model:.2e} |",
        f"| fitted vs true model, independent multisine | {b_model:.2e} |",
        f"| RK4 at 3 kHz vs 15 kHz (true model), independent multisine | {b_floor:.2e} |",
        f"| fitted model vs measured, periods 3-5 | {a_meas_fit:.2e} |",
        f"| true model vs measured, periods 3-5 (noise floor) | {a_meas_true:.2e} |",
    ]
    lines += [f"| published: {name} (multisine test) | {v:.1e} |" for name, v in PUBLISHED]
    lines += [f"| fit wall time (2 periods, {res.iterations} LM iterations) | "
              f"{res.wall_time_s:.1f} s |"]  # fmt: skip

    table = "\n".join(lines)
    print(table)
    write_json(out / "fit_boucwen_benchmark.json", summary)
    (out / "fit_boucwen_benchmark.md").write_text(table + "\n")


if __name__ == "__main__":
    main()
