"""README result 1: parameter recovery of the force model on synthetic data.

Sets 1 and 3 of SPEC Table I, a multisine voltage (0.13-3.3 Hz, peaks about ±75 V), h(0) != 0,
10 s at 2 ms. The data are the force of the physical plant (``plant_force``: the closed loop's
plant equations of SPEC §1, ``piezojax.plant``, run open loop under the voltage, linear between
samples, by the closed loop's Dormand-Prince 5 at 16 steps per sample), not of the fit model:
the noise-free fit then measures the model's gauge and discretisation (RK4, one step per
sample) together with the engine's convergence. Then 1 % Gaussian output noise
(std 0.01 x std(f), SPEC §7), 10 seeds: per parameter, in how many seeds the error is inside the
reported 2-sigma bar.

    python experiments/fit_force_recovery.py --out results/fit_force_recovery [--seeds 10]
        [--extra-seeds 50]

With ``--extra-seeds K`` it also fits K seeds in all (the first 10 are the same) and tabulates how
well calibrated the error bars are: the fraction inside 2σ, and the mean and std over seeds of
error/σ (0 and 1 for exact linearised bars). With K ≥ 50 it also judges them as SPEC §7 does: the
fraction inside 2σ pooled over the parameters must lie in the binomial 95 % band around 95.4 %,
and the std of error/σ of each parameter near 1 (its 95 % range for K seeds is printed, and how
many of the parameters fall outside it, of which 5 % do by chance).
"""

import argparse
import dataclasses
import functools
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

jax.config.update("jax_enable_x64", True)
from piezojax._xla.flags import use_small_loops  # noqa: E402

use_small_loops()  # XLA:CPU's one-kernel loops, before the first computation (xla_flags)

from piezojax.identify import coverage  # noqa: E402
from piezojax.identify.engine import fit  # noqa: E402
from piezojax.identify.model import FitOptions  # noqa: E402
from piezojax.identify.models import FORCE, force_combinations  # noqa: E402
from piezojax.identify.records import Record  # noqa: E402
from piezojax.io import prepare_output_dir, write_csv, write_json  # noqa: E402
from piezojax.models.params import force_coefficients, parameter_set  # noqa: E402
from piezojax.models.plant import force_rate, hysteresis_rate  # noqa: E402
from piezojax.sim.integrate import DOPRI5, rk_step  # noqa: E402

NAMES = ("a1", "a2", "a3", "Ahat", "B", "Gammahat", "f0", "h0")
OPTS = FitOptions(progress=False, warm_start_steps=20, starts=2, max_iterations=100)


def voltage(t, seed=1):
    rng = np.random.default_rng(seed)
    freqs = np.array([0.13, 0.31, 0.57, 0.93, 1.41, 2.17, 3.3])
    ph = rng.uniform(0, 2 * np.pi, freqs.size)
    return 30.0 * np.sin(2 * np.pi * freqs[:, None] * t[None] + ph[:, None]).sum(0)


@functools.partial(jax.jit, static_argnames=("substeps",))
def _plant_force(c, f0, h0, u, dt, substeps):
    v = jnp.diff(u) / dt

    def field(x, vv):
        f, h, uu = x
        hd = hysteresis_rate(c, h, vv)
        return (force_rate(c, f, uu, vv, hd, h, 0.0), hd, vv), None

    def sample(x, vv):
        w = jnp.full((DOPRI5.stages,), vv)

        def sub(_, x):
            return rk_step(field, x, dt / substeps, w, DOPRI5)[0]

        x = lax.fori_loop(0, substeps, sub, x)
        return x, x[0]

    x0 = (jnp.asarray(f0, u.dtype), jnp.asarray(h0, u.dtype), u[0])
    _, f = lax.scan(sample, x0, v)
    return jnp.concatenate([x0[0][None], f])


def plant_force(c, t, u, f0, h0, substeps=16):
    """The contact force [mN] of the plant with force coefficients ``c`` at the samples ``t``:
    SPEC §1 as the closed loop integrates it (``plant.force_rate``, ``plant.hysteresis_rate``,
    state (f, h, u) with u' = v), open loop, no disturbance, from f(0) = ``f0``, h(0) = ``h0``;
    the voltage ``u`` linear between samples; ``substeps`` Dormand-Prince 5 steps per sample."""
    dt = float(t[1] - t[0])
    return np.asarray(_plant_force(c, f0, h0, jnp.asarray(u), dt, substeps))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--extra-seeds", type=int, default=0,
                    help="also fit this many seeds (the first --seeds included) for a "
                    "calibration summary of the error bars")  # fmt: skip
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args()
    out = prepare_output_dir(args.out, force=args.force)
    t = np.arange(0, 10.0, 2e-3)
    u = voltage(t)
    summary = {}
    many_lines = ["| set | parameter | inside 2σ | mean of error/σ | std of error/σ | "
                  "std of estimates / mean σ |", "|---|---|---|---|---|---|"]  # fmt: skip
    lines = ["| set | noise | parameter | true | fitted (seed 0) | rel. error | 2σ/true | "
             "inside 2σ |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for number in (1, 3):
        c = force_coefficients(parameter_set(number))
        truth = dict(force_combinations(c), delta=0.0, f0=0.5, h0=0.3 * float(c.a5))
        y = plant_force(c, t, u, f0=truth["f0"], h0=0.3)  # the physical plant, h(0) = 0.3
        if number == 1:
            write_csv(out / "synthetic_set1.csv", dict(time_s=t, voltage_V=u, force_mN=y))
        # noise-free: the fit's RK4 at one step per sample (as OPTS and configs/fit_force.toml),
        # and at four, which shrinks the model's discretisation error (the bias that is left)
        for sub in (1, 4):
            t0 = time.perf_counter()
            res = fit(FORCE, [Record(t, u, y)], None, dataclasses.replace(OPTS, substeps=sub))
            rel = {n: abs(res.scalar_params()[n] - truth[n]) / abs(truth[n]) for n in NAMES}
            key = f"set{number}_noise_free" + ("" if sub == 1 else f"_substeps{sub}")
            summary[key] = dict(rel_error=rel, wall_time_s=time.perf_counter() - t0,
                                converged=res.converged, iterations=res.iterations,
                                nrmse=res.nrmse, substeps=sub)  # fmt: skip
            for n in NAMES:
                lines.append(f"| {number} | 0 (RK4 x{sub}) | {n} | {truth[n]:.6g} | "
                             f"{res.scalar_params()[n]:.6g} | {rel[n]:.1e} | – | – |")  # fmt: skip
        errs, sigmas, first = {n: [] for n in NAMES}, {n: [] for n in NAMES}, None
        conv, sig_hat = [], []
        n_seeds = max(args.seeds, args.extra_seeds)
        for seed in range(n_seeds):
            noise = np.random.default_rng(100 + seed).standard_normal(y.size)
            r = fit(FORCE, [Record(t, u, y + 0.01 * np.std(y) * noise)], None, OPTS)
            first = first or r
            conv.append(bool(r.converged))
            sig_hat.append(r.rmse / (0.01 * np.std(y)))  # sigma estimate / true noise std
            for n in NAMES:
                errs[n].append(r.scalar_params()[n] - truth[n])
                sigmas[n].append(r.std_errors[n])
        e_arr = {n: np.asarray(errs[n]) for n in NAMES}
        s_arr = {n: np.asarray(sigmas[n]) for n in NAMES}
        inside = {n: int(np.sum(np.abs(e_arr[n][: args.seeds]) <= 2 * s_arr[n][: args.seeds]))
                  for n in NAMES}  # fmt: skip
        many = {n: dict(inside_2sigma=int(np.sum(np.abs(e_arr[n]) <= 2 * s_arr[n])),
                        # calibration: std over seeds of error/sigma (1 for exact bars), and
                        # the empirical std of the estimates over the mean reported sigma
                        z_std=float(np.std(e_arr[n] / s_arr[n])),
                        z_mean=float(np.mean(e_arr[n] / s_arr[n])),
                        spread_over_sigma=float(np.std(e_arr[n]) / np.mean(s_arr[n])))
                for n in NAMES}  # fmt: skip
        summary[f"set{number}_noise_1pct"] = dict(
            inside_2sigma=inside, seeds=args.seeds, errors=errs, std_errors=sigmas,
            converged=conv, rmse_over_noise_std=sig_hat, many_seeds=dict(seeds=n_seeds, **many),
        )  # fmt: skip
        for n in NAMES:
            lines.append(f"| {number} | 1 % | {n} | {truth[n]:.6g} | {first.scalar_params()[n]:.6g}"
                         f" | {abs(errs[n][0]) / abs(truth[n]):.1e} | "
                         f"{2 * sigmas[n][0] / abs(truth[n]):.1e} | {inside[n]}/{args.seeds} |")  # fmt: skip
        if n_seeds > args.seeds:
            many_lines.append(f"| {number} | all {n_seeds} converged: {all(conv)} | | | |")
            for n in NAMES:
                m = many[n]
                many_lines.append(f"| {number} | {n} | {m['inside_2sigma']}/{n_seeds} | "
                                  f"{m['z_mean']:+.2f} | {m['z_std']:.2f} | "
                                  f"{m['spread_over_sigma']:.2f} |")  # fmt: skip
    table = "\n".join(lines)
    if len(many_lines) > 2:
        table += "\n\n" + "\n".join(many_lines)
    noisy = {k: summary[f"set{k}_noise_1pct"] for k in (1, 3)}
    pooled_e = {f"set{k}.{n}": v["errors"][n] for k, v in noisy.items() for n in NAMES}
    pooled_s = {f"set{k}.{n}": v["std_errors"][n] for k, v in noisy.items() for n in NAMES}
    if min(len(v) for v in pooled_e.values()) >= 50:  # SPEC §7 asks for 50 seeds or more
        verdict = coverage.judge(pooled_e, pooled_s)
        summary["calibration_spec7"] = verdict
        table += "\n\nSPEC §7: " + "\nSPEC §7: ".join(coverage.lines(verdict))
    print(table)
    write_json(out / "fit_force_recovery.json", summary)
    (out / "fit_force_recovery.md").write_text(table + "\n")


if __name__ == "__main__":
    main()
