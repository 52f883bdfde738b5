"""README result 4: piezojax's fit against ``scipy.optimize.least_squares``, like for like.

Two problems, each with the same model, data, residual function (the same compiled JAX
free-run simulation, the same unconstrained scaled coordinates) and the same start:

- ``benchmark``: the Bouc-Wen benchmark fit of result 2 (configs/fit_boucwen_benchmark.toml,
  periods 1-2, generic start, 9 free parameters);
- ``force``: the noise-free parameter recovery of result 1, set 1 (force model, multisine
  voltage, 8 free parameters, started from the model's generic default guess; the data are the
  physical plant's force, ``fit_force_recovery.plant_force``).

Optimisers: piezojax (Levenberg-Marquardt, exact forward-mode Jacobian, one start, no Adam warm
start); scipy ``least_squares`` (``trf``, 2-point finite differences, ``x_scale="jac"``, the
user's usual choice); and scipy ``trf`` with the exact JAX Jacobian (to separate the
optimiser from the Jacobian). Times: *cold* includes JIT compilation (a fresh process's first
call), *warm* is the best of two repeats with everything compiled (piezojax: the XLA
compilation cache in a temporary directory turns the second call's compile into a cache hit;
tracing is still included). piezojax's time includes its error-bar Jacobian and SVD, which
scipy does not compute. Residual evaluations are counted as simulations: a forward-mode
Jacobian is one simulation carrying p tangents, a 2-point FD Jacobian is p simulations.

    python experiments/fit_vs_scipy.py --out results/fit_vs_scipy
"""

import argparse
import dataclasses
import pathlib
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)
from piezojax._xla.flags import use_small_loops  # noqa: E402

use_small_loops()  # XLA:CPU's one-kernel loops, before the first computation (piezojax._xla.flags)
jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="piezojax_jit_"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)

from scipy.optimize import least_squares  # noqa: E402

from piezojax.config.fit import load_fit_config  # noqa: E402
from piezojax.identify.engine import fit  # noqa: E402
from piezojax.identify.model import FitOptions  # noqa: E402
from piezojax.identify.models import FORCE, force_combinations  # noqa: E402
from piezojax.identify.problem import Problem as _Problem  # noqa: E402
from piezojax.identify.records import Record  # noqa: E402
from piezojax.identify.statistics import statistics as _statistics  # noqa: E402
from piezojax.io import prepare_output_dir, write_json  # noqa: E402
from piezojax.models.params import force_coefficients, parameter_set  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
BW_TRUE = dict(m=2.0, c=10.0, k=5e4, A=5e4, B=800.0, Gamma=-1100.0)


def benchmark_problem():
    cfg = load_fit_config(ROOT / "configs" / "fit_boucwen_benchmark.toml")
    d = cfg.data
    full = cfg.record(window=False)
    opts = dataclasses.replace(cfg.options, progress=False, starts=1, warm_start_steps=0)
    return cfg.model, [full.window(d.t_start, d.t_end)], dict(cfg.specs), opts, BW_TRUE


def _force_problem():
    from fit_force_recovery import plant_force, voltage

    t = np.arange(0, 10.0, 2e-3)
    u = voltage(t)
    c = force_coefficients(parameter_set(1))
    truth = dict(force_combinations(c), delta=0.0, f0=0.5, h0=0.3 * float(c.a5))
    y = plant_force(c, t, u, f0=truth["f0"], h0=0.3)  # the physical plant (result 1)
    opts = FitOptions(progress=False, starts=1, warm_start_steps=0, max_iterations=200)
    return FORCE, [Record(t, u, y)], {}, opts, truth


def _rel_err(params, truth, names):
    return max(abs(params[n] - truth[n]) / abs(truth[n]) for n in names)


def compare(name, model, records, specs, opts, truth):
    rows, out = [], {}
    names = [n for n in truth if n in model.param_names and n != "delta"]
    # piezojax: cold (first call in this process), then warm (compile cache hit)
    t0 = time.perf_counter()
    res = fit(model, records, specs, opts)
    cold = time.perf_counter() - t0
    warm = []
    for _ in range(2):
        t0 = time.perf_counter()
        res = fit(model, records, specs, opts)
        warm.append(time.perf_counter() - t0)
    all_specs = dict(model.default_specs(), **specs)
    prob = _Problem(model, all_specs, records, opts)
    p = prob.p_count
    x_best = np.array([res.scalar_params()[n] for n in prob.free])
    stats_s = []
    for _ in range(2):  # the error-bar Jacobian + SVD inside piezojax's time (scipy has none)
        t0 = time.perf_counter()
        _statistics(prob, x_best, opts)
        stats_s.append(time.perf_counter() - t0)
    out["piezojax"] = dict(cold_s=cold, warm_s=min(warm), error_bars_s=min(stats_s), cost=res.cost, iterations=res.iterations,
                           converged=res.converged, message=res.message,
                           simulations=dict(jacobians=res.iterations, residuals=res.iterations + 1),
                           max_rel_error=_rel_err(res.scalar_params(), truth, names))  # fmt: skip
    # scipy on the same compiled residual, same coordinates, same start
    z0 = prob.unconstrained(prob.initial_physical())
    for label, jac in (("scipy_fd", "2-point"), ("scipy_exact_jac", "jax")):
        t0 = time.perf_counter()
        resid = jax.jit(prob.residual)
        fun = lambda z, f=resid: np.asarray(f(jnp.asarray(z)))  # noqa: E731
        if jac == "jax":
            jf = jax.jit(jax.jacfwd(prob.residual))
            jac_fn = lambda z, f=jf: np.asarray(f(jnp.asarray(z)))  # noqa: E731
            jac_fn(z0)
        fun(z0)
        compile_s = time.perf_counter() - t0
        times = []
        for _ in range(2):
            t0 = time.perf_counter()
            sol = least_squares(fun, z0, jac=jac_fn if jac == "jax" else jac, method="trf",
                                x_scale="jac", max_nfev=2000)  # fmt: skip
            times.append(time.perf_counter() - t0)
        x = np.asarray(prob.physical(jnp.asarray(sol.x)))
        params = dict(dict(zip(prob.free, x.tolist(), strict=True)))
        njev = int(sol.njev) if sol.njev is not None else 0
        sims = (dict(residuals=int(sol.nfev), fd_columns=njev * p) if jac == "2-point"
                else dict(residuals=int(sol.nfev), jacobians=njev))  # fmt: skip
        out[label] = dict(cold_s=compile_s + times[0], warm_s=min(times), cost=float(sol.cost),
                          iterations=njev, nfev=int(sol.nfev), status=int(sol.status),
                          message=sol.message, simulations=sims,
                          max_rel_error=_rel_err(params, truth, names))  # fmt: skip
    for label, desc in (("piezojax", "piezojax LM, exact jacfwd Jacobian"),
                        ("scipy_fd", "scipy least_squares trf, 2-point FD"),
                        ("scipy_exact_jac", "scipy least_squares trf, exact JAX Jacobian")):  # fmt: skip
        o = out[label]
        s = o["simulations"]
        sims = (f"{s['jacobians']} Jacobians + {s['residuals']} residuals" if "jacobians" in s
                else f"{s['residuals']} residuals + {s['fd_columns']} FD columns")  # fmt: skip
        warm = f"{o['warm_s']:.1f}"
        if "error_bars_s" in o:
            warm += f" (error bars {o['error_bars_s']:.1f})"
        rows.append(f"| {name} | {desc} | {o['cold_s']:.1f} | {warm} | "
                    f"{o['iterations']} | {sims} | {o['cost']:.6e} | {o['max_rel_error']:.1e} |")  # fmt: skip
    return rows, out


def main():
    import sys

    sys.path.insert(0, str(ROOT / "experiments"))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args()
    out = prepare_output_dir(args.out, force=args.force)
    rows = ["| problem | optimiser | cold [s] | warm [s] | iterations | simulations | final cost | "
            "max rel. error vs truth |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    summary = dict(p_benchmark=9, p_force=8)
    for name, make in (("benchmark", benchmark_problem), ("force", _force_problem)):
        r, o = compare(name, *make())
        rows += r
        summary[name] = o
        print("\n".join(r), flush=True)
    table = "\n".join(rows)
    print(table)
    write_json(out / "fit_vs_scipy.json", summary)
    (out / "fit_vs_scipy.md").write_text(table + "\n")


if __name__ == "__main__":
    main()
