r"""Output-error identification of any state-space model from input/output records: ``fit``.

A :class:`~piezojax.identify.model.Model` is a vector field $x' = F_\theta(x, w)$ with
$w = (u, u')$ the input and its derivative at the solver's stage times, an output map
$y = g_\theta(x)$, an initial state built from parameters, a default parameter spec and a stated
gauge. The engine knows nothing else about it (``piezojax.identify.models`` holds the project's
instances). Its parts, one job each:

- ``model``: ``Model``, ``ParamSpec`` (bounds, and the unconstrained coordinate the optimisers
  work in), ``FitOptions``, ``FitError``;
- ``records``: ``Record``, and reading records from CSV files;
- ``simulate``: the input at the stage times, the free run of one record, ``predict``;
- ``problem``: the loss (the output error of the free run, over several records, padded and
  masked) and the checked set-up of a fit;
- ``lm``: the optimisers, Adam then Levenberg–Marquardt, on every start side by side;
- ``statistics``: standard errors, correlation, singular values at the optimum, and why a fit's
  numbers are not finite;
- here: ``fit`` (set-up, the multi-start optimisation, the best start, the result) and
  :class:`FitResult`.

Several starts (the guess, then random perturbations of $z$) run side by side in one
``vmap``-ed, compiled call; the best start is kept.

A fit has converged (``FitResult.converged``) only where LM stopped by one of its criteria and
the loss, the rmse, the Jacobian and the error bars at the optimum are finite; otherwise
``message`` says what failed, where (the start, the parameters, the first sample whose simulated
output is not finite) and what to try. A record whose output's sum of squares overflows float64
is refused before fitting (:class:`~piezojax.identify.model.FitError`).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from piezojax.identify.lm import adam_warm_start, levenberg_marquardt, status_message
from piezojax.identify.model import FitOptions, Model, ParamSpec
from piezojax.identify.problem import Problem, build_problem
from piezojax.identify.records import Record
from piezojax.identify.statistics import (
    ADVICE,
    first_nonfinite,
    no_statistics,
    nonfinite_loss,
    statistics,
)

#: The options of a fit that is given none (a frozen dataclass, shared safely).
_DEFAULT_OPTIONS = FitOptions()


@dataclasses.dataclass(frozen=True)
class FitResult:
    """What a fit found. ``params``: every parameter (initial-state ones as lists, one value per
    record); ``std_errors``: free parameters only (``None`` for fixed ones, NaN for those in
    ``at_bound``: free parameters that ended at a bound, ``"lower"`` or ``"upper"``, held there
    for the others' error bars, ``statistics.AT_BOUND``); ``correlation`` over ``free_names``
    (initial states of several records are suffixed ``[r]``)."""

    model: str
    gauge: str
    params: dict[str, Any]
    fixed: tuple[str, ...]
    free_names: tuple[str, ...]
    std_errors: dict[str, Any]
    correlation: np.ndarray
    singular_values: np.ndarray
    condition_number: float
    rmse: float
    nrmse: float
    cost: float
    iterations: int  # LM iterations of the best start (until it stopped)
    warm_start_steps: int
    converged: bool
    message: str
    wall_time_s: float
    n_samples: int
    start_costs: np.ndarray
    warnings: tuple[str, ...]
    near_null: str
    at_bound: dict[str, str] = dataclasses.field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["correlation"] = np.asarray(self.correlation).tolist()
        d["singular_values"] = np.asarray(self.singular_values).tolist()
        d["start_costs"] = np.asarray(self.start_costs).tolist()
        d["fixed"] = list(self.fixed)
        d["free_names"] = list(self.free_names)
        d["warnings"] = list(self.warnings)
        return d

    def scalar_params(self, record: int = 0) -> dict[str, float]:
        """Every parameter as a float (initial states: those of ``record``)."""
        return {k: float(v[record]) if isinstance(v, list) else float(v)
                for k, v in self.params.items()}  # fmt: skip


def fit(
    model: Model,
    records: Sequence[Record],
    specs: Mapping[str, ParamSpec] | None = None,
    options: FitOptions = _DEFAULT_OPTIONS,
    starts: np.ndarray | None = None,
) -> FitResult:
    """Fit ``model`` to ``records`` by output error (module docstring).

    ``specs`` overrides the model's defaults by name (unknown names raise). ``starts``: optional
    explicit initial guesses, shape (K, p) in physical units over the free parameters (in
    ``model.param_names`` order, initial states repeated per record); default: the specs'
    values, then ``options.starts - 1`` random perturbations of the unconstrained coordinates.
    Warns (``UserWarning``) on non-convergence and on near-collinear parameters.
    """
    t_start = time.perf_counter()
    prob = build_problem(model, records, specs, options)
    run = _multi_start(prob, prob.starting_points(starts), options)
    result, to_warn = _result(prob, run, t_start)
    for m in to_warn:
        warnings.warn(m, stacklevel=2)
    return result


@dataclasses.dataclass(frozen=True)
class _Run:
    """What the optimisers left of every start: the starts, the points reached, their costs,
    status codes and LM iterations, and the Adam steps taken."""

    z_starts: np.ndarray
    Z: jax.Array
    costs: np.ndarray
    status: np.ndarray
    its: np.ndarray
    warm_start_steps: int


def _multi_start(prob: Problem, z_starts: np.ndarray, opts: FitOptions) -> _Run:
    """Adam then Levenberg–Marquardt from every start, side by side (``lm``)."""
    Z = jnp.asarray(z_starts)
    bar = _progress(opts, Z.shape[0])
    Z, costs, steps_done = adam_warm_start(prob.residual, Z, opts, bar)
    Z, costs, status, its = levenberg_marquardt(prob.residual, Z, costs, opts, bar)
    bar.close()
    return _Run(z_starts, Z, np.asarray(costs), np.asarray(status), np.asarray(its), steps_done)


def _result(prob: Problem, run: _Run, t_start: float) -> tuple[FitResult, list[str]]:
    """The best start's result, and the warnings to give (non-convergence, then collinearity).

    A fit has converged only where the optimiser stopped by one of its criteria AND the loss,
    the rmse, the Jacobian and the error bars at the optimum are all finite numbers: a loss of
    inf or nan stops LM's damping at its limit (status 4) without any step taken, which is not
    convergence. Infinite error bars of a rank-deficient Jacobian (a gauge or a parameter the
    data do not determine, warned about) are a verdict on the minimum, not a failure to reach
    it, and do not count against convergence."""
    finite = np.isfinite(run.costs)
    best = int(np.argmin(np.where(finite, run.costs, np.inf)))
    code, iterations = int(run.status[best]), int(run.its[best])
    x_best = np.asarray(prob.physical(run.Z[best]))
    if not finite.any():
        failure = nonfinite_loss(prob, run.z_starts)
        stats = no_statistics(prob, x_best.size, failure)
    else:
        stats = statistics(prob, x_best, prob.opts)
        failure = stats.get("failure")
    rmse = _rmse(prob, x_best)
    if failure is None and not math.isfinite(rmse):
        where = first_nonfinite(prob, x_best)
        why = ("the squared residuals overflow float64" if where is None
               else f"the simulated output is not finite from {where}")  # fmt: skip
        failure = f"the rmse at the optimum is {rmse} ({why}); {ADVICE}"
    warning, message = _verdict(failure, code, iterations, float(run.costs[best]))
    head = [warning] if warning is not None else []
    result = FitResult(
        model=prob.model.name,
        gauge=prob.model.gauge,
        params=_params_dict(prob, x_best),
        fixed=tuple(n for n in prob.model.param_names if prob.specs[n].fixed),
        free_names=tuple(stats["names"]),
        std_errors=stats["std_errors"],
        correlation=stats["correlation"],
        singular_values=stats["singular_values"],
        condition_number=stats["condition_number"],
        rmse=rmse,
        nrmse=rmse / prob.y_scale,
        cost=float(run.costs[best]),
        iterations=iterations,
        warm_start_steps=run.warm_start_steps,
        converged=code > 0 and failure is None,
        message=message,
        wall_time_s=time.perf_counter() - t_start,
        n_samples=prob.n,
        start_costs=run.costs,
        warnings=tuple(head + stats["warnings"] + stats["collinear"]),
        near_null=stats["near_null"],
        at_bound=dict(stats.get("at_bound", {})),
    )
    return result, head + stats["collinear"]


def _rmse(prob: Problem, x: np.ndarray) -> float:
    """The root mean square output error over the loss's samples at ``x``."""
    e = np.asarray(prob.error(jnp.asarray(x)))
    with np.errstate(over="ignore", invalid="ignore"):
        return float(np.sqrt(np.sum(e * e) / prob.n))


def _verdict(failure: str | None, code: int, iterations: int, cost: float):
    """``(warning or None, message)`` of a fit: a failure, LM's iterations running out (status
    0), or the status message of the criterion that stopped it."""
    if failure is not None:
        msg = f"the fit did not converge: {failure}"
        return msg, msg
    if code == 0:
        msg = (f"the fit did not converge in {iterations} Levenberg-Marquardt iterations "
               f"(cost {cost:.4g}); raise optimizer.max_iterations or improve the initial "
               "guess")  # fmt: skip
        return msg, msg
    return None, status_message(code)


def _progress(opts: FitOptions, K: int):
    from tqdm.auto import tqdm

    total = int(math.ceil(opts.warm_start_steps / opts.chunk) * opts.chunk) + opts.max_iterations
    return tqdm(total=total, desc=f"fit ({K} starts)", disable=not opts.progress, file=sys.stderr,
                leave=False)  # fmt: skip


def _params_dict(prob: Problem, x: np.ndarray) -> dict[str, Any]:
    """Every parameter by name: initial states as lists (one value per record), the others as
    floats, fixed ones at their spec's value."""
    free = {n: np.asarray(v) for n, v in prob.split(np.asarray(x)).items()}
    out: dict[str, Any] = {}
    for n in prob.model.param_names:
        v = free[n] if n in free else np.full(prob.R, prob.specs[n].value)
        if n in prob.model.initial_names:
            out[n] = [float(a) for a in np.broadcast_to(v, (prob.R,))]
        else:
            out[n] = float(np.ravel(v)[0])
    return out


__all__ = ["FitResult", "fit"]
