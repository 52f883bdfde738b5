r"""The statistics of a fit at its optimum, and why a fit's numbers are not finite.

At the optimum the Jacobian with respect to the physical parameters gives the standard errors
$\sqrt{\operatorname{diag}(\hat\sigma^2 (J^\top J)^{-1})}$, $\hat\sigma^2 = \text{SSR}/(n - p)$
(valid for white output noise; band-limited noise makes them optimistic), the correlation
matrix, and the singular values of the relatively scaled Jacobian $J\,\operatorname{diag}(|x|)$;
near-collinear parameters and near-null directions (a gauge left free) are warned about. Where
one of them cannot be computed in finite numbers, the statistics are NaN and ``failure`` says
why, where (the parameters, the first sample whose simulated output is not finite) and what to
try.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from piezojax.identify.model import FitOptions
from piezojax.identify.problem import Problem

#: What to try when a fit's numbers are not finite (the model overflows on the data).
ADVICE = ("check the units of the input and output columns (data.input_unit, data.output_unit), "
          "start from an initial guess of the right order of magnitude ([params.NAME] value), "
          "or integrate more finely (model.substeps) if the model is stiff there")  # fmt: skip

#: Singular values below this fraction of the largest count as zero (a rank-deficient Jacobian).
RANK_TOLERANCE = 1e-13


def first_nonfinite(prob: Problem, x: np.ndarray) -> str | None:
    """Where the simulated output first stops being finite, as ``t = ... s of record '...'``
    (``None`` where it is finite throughout)."""
    y = np.asarray(prob.simulate(jnp.asarray(x)))
    for r, (name, t) in enumerate(zip(prob.names, prob.times, strict=True)):
        bad = np.nonzero(~np.isfinite(y[r, : t.size]))[0]
        if bad.size:
            return f"t = {t[bad[0]]:.6g} s of record '{name}'"
    return None


def _where_nonfinite(prob: Problem, x: np.ndarray) -> str:
    where = first_nonfinite(prob, x)
    if where is None:
        return ("the simulated output is finite: the model is not differentiable there, e.g. a "
                "square root or |.|^n at 0 or a parameter at a singular value")  # fmt: skip
    return f"the simulated output is not finite from {where}"


def nonfinite_loss(prob: Problem, z_starts: np.ndarray) -> str:
    """Why the loss is not finite at any start: where start 0 (the initial guess) overflows."""
    x0 = np.asarray(prob.physical(jnp.asarray(z_starts[0])))
    guess = ", ".join(f"{n} = {v:.3g}" for n, v in zip(prob.free_labels(), x0, strict=True))
    return (f"the loss is not finite at any of the {len(z_starts)} start(s) (start 0, the "
            f"initial guess {guess}: {_where_nonfinite(prob, x0)}); {ADVICE}")  # fmt: skip


def _with_fixed(prob: Problem, std: dict[str, Any]) -> dict[str, Any]:
    """``std`` with ``None`` for every fixed parameter."""
    for n in prob.model.param_names:
        if prob.specs[n].fixed:
            std[n] = None
    return std


def no_statistics(prob: Problem, p: int, failure: str) -> dict[str, Any]:
    """The statistics of a fit whose error bars cannot be computed: NaN for every free
    parameter (``None`` for fixed ones, as always), and the reason in ``failure``."""
    names = prob.free_labels()
    std = _with_fixed(prob, dict.fromkeys(names, math.nan))
    return dict(names=names, std_errors=std, correlation=np.full((p, p), np.nan),
                singular_values=np.full(p, np.nan), condition_number=math.inf, near_null="",
                collinear=[], warnings=[], failure=failure)  # fmt: skip


class _Unavailable(Exception):
    """The statistics cannot be computed in finite numbers; the argument says why."""


#: A free parameter whose distance to a bound is at most this fraction of its initial distance
#: (of the interval, with both bounds) ended at that bound: the optimiser drove it there
#: (z → −∞ in the unconstrained coordinate, where it no longer moves x). Its estimate is
#: one-sided, with no symmetric error bar, and the others' bars are computed with it held there,
#: as for a fixed parameter; otherwise its near-zero column (scaled by |x|) made the whole
#: Jacobian rank deficient and every error bar infinite (a Prandtl-Ishlinskii fit whose weights
#: go to 0).
AT_BOUND = 1e-6


def at_bound(prob: Problem, x: np.ndarray) -> dict[str, str]:
    """The free entries of ``x`` (by label) that ended at a bound: ``"lower"`` or ``"upper"``."""
    out, i = {}, 0
    labels = prob.free_labels()
    for n, size in zip(prob.free, prob.sizes, strict=True):
        sp = prob.specs[n]
        lo, hi = sp.lower, sp.upper
        for v in np.asarray(x[i : i + size], float):
            if math.isfinite(lo) and math.isfinite(hi):
                width_lo = width_hi = hi - lo
            else:
                width_lo = width_hi = abs(sp.value - (lo if math.isfinite(lo) else hi))
            if math.isfinite(lo) and v - lo <= AT_BOUND * width_lo:
                out[labels[i]] = "lower"
            elif math.isfinite(hi) and hi - v <= AT_BOUND * width_hi:
                out[labels[i]] = "upper"
            i += 1
    return out


def _scaled_jacobian(prob: Problem, x: np.ndarray, names: list[str], n_free: int):
    """The Jacobian scaled by the parameters $J\\,\\operatorname{diag}(|x|)$ (1 for a zero
    parameter), the scale and $\\hat\\sigma^2$ = SSR/(n − ``n_free``), the parameters at a
    bound not counted; ``_Unavailable`` where they are not finite."""
    J = np.asarray(jax.jacfwd(prob.error)(jnp.asarray(x)))  # (n_all, p), output units
    e = np.asarray(prob.error(jnp.asarray(x)))
    p = x.size
    bad = [names[i] for i in range(p) if not np.all(np.isfinite(J[:, i]))]
    if bad:
        raise _Unavailable(f"the Jacobian at the optimum is not finite with respect to "
                           f"{', '.join(bad)} ({_where_nonfinite(prob, x)}); {ADVICE}")  # fmt: skip
    scale = np.where(np.abs(x) > 0, np.abs(x), 1.0)
    with np.errstate(over="ignore", invalid="ignore"):
        sigma2 = float(e @ e) / max(prob.n - n_free, 1)
        Js = J * scale[None, :]
    if not math.isfinite(sigma2):
        raise _Unavailable("the residual's sum of squares overflows float64 at the optimum "
                           f"(residuals up to {np.max(np.abs(e)):.3g} "
                           f"{prob.model.output_unit}); {ADVICE}")  # fmt: skip
    bad = [names[i] for i in range(p) if not np.all(np.isfinite(Js[:, i]))]
    if bad:
        sizes = ", ".join(f"{names[i]} = {x[i]:.3g}" for i in range(p) if names[i] in bad)
        raise _Unavailable(f"the Jacobian scaled by the parameters overflows float64 for "
                           f"{sizes}; {ADVICE}")  # fmt: skip
    return Js, scale, sigma2


def _svd(Js: np.ndarray):
    """$(S, V^\\top)$ of the scaled Jacobian; ``_Unavailable`` where they are not finite or zero."""
    try:
        _, S, Vt = np.linalg.svd(Js, full_matrices=False)
    except np.linalg.LinAlgError as err:
        raise _Unavailable(f"the singular value decomposition of the Jacobian at the optimum "
                           f"failed ({err}; its entries span "
                           f"{np.min(np.abs(Js[Js != 0]), initial=np.inf):.3g} to "
                           f"{np.max(np.abs(Js)):.3g}); {ADVICE}") from None  # fmt: skip
    if not np.all(np.isfinite(S)):
        raise _Unavailable(f"the singular values of the Jacobian at the optimum are not finite; "
                           f"{ADVICE}")  # fmt: skip
    if not S[0] > 0:
        raise _Unavailable("the Jacobian at the optimum is zero: the output does not depend on "
                           "any free parameter there; start elsewhere or fix the parameters "
                           "that have no effect")  # fmt: skip
    return S, Vt


def _error_bars(S, Vt, sigma2, scale, names):
    """Standard errors and correlation from the SVD of the scaled Jacobian (directions with a
    singular value below ``RANK_TOLERANCE`` get infinite error bars)."""
    p = S.size
    tiny = S <= S[0] * RANK_TOLERANCE
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        inv = np.where(tiny, 0.0, 1.0 / np.where(tiny, 1.0, S) ** 2)
        cov_s = (Vt.T * inv) @ Vt * sigma2
        cov = cov_s * scale[:, None] * scale[None, :]
        se = np.sqrt(np.maximum(np.diag(cov), 0.0))
        se = np.where(np.isin(np.arange(p), np.nonzero(tiny)[0]), np.inf, se)
        d = np.sqrt(np.maximum(np.diag(cov_s), 1e-300))
        corr = cov_s / d[:, None] / d[None, :]
    bad = [names[i] for i in range(p) if np.isnan(se[i]) or not np.all(np.isfinite(corr[i]))]
    if bad:
        raise _Unavailable(f"the error bars of {', '.join(bad)} are not finite (the covariance "
                           f"overflows: singular values {S[-1]:.3g} to {S[0]:.3g}); "
                           f"{ADVICE}")  # fmt: skip
    if tiny.any():
        se = np.full(p, np.inf)
    return se, corr, bool(tiny.any())


def _near_null(S, Vt, names) -> str:
    """The direction of the smallest singular value, its four largest components."""
    v = Vt[-1]
    order = np.argsort(-np.abs(v))
    near = " ".join(f"{v[i]:+.3f}*{names[i]}" for i in order[:4] if abs(v[i]) > 0.05)
    return f"smallest relative singular value {S[-1] / S[0]:.3e} along: {near}"


def _collinear(corr, names, threshold: float) -> list[str]:
    """A message for every pair of parameters whose |correlation| exceeds ``threshold``."""
    out = []
    p = len(names)
    for i in range(p):
        for j in range(i + 1, p):
            if abs(corr[i, j]) > threshold:
                out.append(f"parameters {names[i]} and {names[j]} are near-collinear "
                           f"(correlation {corr[i, j]:+.4f}); their error bars are large "
                           "together")  # fmt: skip
    return out


def statistics(prob: Problem, x: np.ndarray, opts: FitOptions) -> dict[str, Any]:
    """Standard errors, correlation and relative singular values at the optimum ``x``; where
    one of them cannot be computed in finite numbers, ``no_statistics`` with the reason
    (``failure``: the parameters whose Jacobian columns are not finite, an overflow, an SVD
    that failed)."""
    names = prob.free_labels()
    p = x.size
    bounded = at_bound(prob, x)
    keep = [i for i, n in enumerate(names) if n not in bounded]
    inner = [names[i] for i in keep]
    warns: list[str] = []
    if bounded:
        groups: dict[tuple[str, float], list[str]] = {}
        for n, side in bounded.items():
            groups.setdefault((side, _bound(prob, n, side)), []).append(n)
        where = "; ".join(f"{', '.join(ns)} at {'its' if len(ns) == 1 else 'their'} {side} "
                          f"bound {b:g}" for (side, b), ns in groups.items())  # fmt: skip
        est, it = ("A one-sided estimate", "it") if len(bounded) == 1 else (
            "One-sided estimates", "them")  # fmt: skip
        warns.append(f"ended at a bound: {where}. {est} with no error bar (NaN); the other error "
                     f"bars are computed with {it} held there, as if fixed (fix {it}, or drop "
                     f"{it} from the model, to say so)")  # fmt: skip
    se, corr = np.full(p, np.nan), np.full((p, p), np.nan)
    if not keep:
        std = _with_fixed(prob, dict(zip(names, se.tolist(), strict=True)))
        return dict(names=names, std_errors=std, correlation=corr, singular_values=np.zeros(0),
                    condition_number=math.nan, near_null="", collinear=[], warnings=warns,
                    at_bound=bounded)  # fmt: skip
    try:
        Js, scale, sigma2 = _scaled_jacobian(prob, x, names, len(keep))
        S, Vt = _svd(Js[:, keep])
        se_k, corr_k, rank_deficient = _error_bars(S, Vt, sigma2, scale[keep], inner)
    except _Unavailable as why:
        out = no_statistics(prob, p, str(why))
        out.update(at_bound=bounded, warnings=warns)
        return out
    se[keep] = se_k
    corr[np.ix_(keep, keep)] = corr_k
    cond = float(S[0] / S[-1]) if S[-1] > 0 else math.inf
    if rank_deficient:
        warns.append("the Jacobian is rank deficient: a gauge or a parameter the data do not "
                     "determine is left free; fix it (see near_null)")  # fmt: skip
    std = _with_fixed(prob, dict(zip(names, [float(s) for s in se], strict=True)))
    return dict(names=names, std_errors=std, correlation=corr, singular_values=S / S[0],
                condition_number=cond, near_null=_near_null(S, Vt, inner),
                collinear=_collinear(corr_k, inner, opts.correlation_warning),
                warnings=warns, at_bound=bounded)  # fmt: skip


def _bound(prob: Problem, label: str, side: str) -> float:
    sp = prob.specs[label.split("[")[0]]
    return sp.lower if side == "lower" else sp.upper


__all__ = ["ADVICE", "AT_BOUND", "at_bound", "first_nonfinite", "no_statistics", "nonfinite_loss",
           "statistics"]  # fmt: skip
