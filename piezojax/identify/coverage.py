r"""Are a fit's error bars right? SPEC §7's judgement over many noise seeds.

Refit the same problem under ``k`` independent noise draws; for each parameter collect the errors
(fitted − true) and the reported standard errors σ. Exact linearised bars put a Gaussian error
inside ±2σ with probability $\operatorname{erf}(\sqrt2) = 95.4\,\%$, and make error/σ standard
normal. SPEC §7 asks (with k ≥ 50):

- the fraction inside 2σ, pooled over the parameters, lies in the central 95 % band of a
  Binomial(n, 0.954) count, n = k × the number of parameters;
- the std of error/σ of each parameter is near 1. Its central 95 % range for k seeds is
  $\sqrt{\chi^2_{k-1}/k}$ (the std as ``np.std`` computes it, ddof 0); 5 % of calibrated
  parameters fall outside it by chance, so the count outside is reported beside that expectation.

Used by ``experiments/fit_force_recovery.py``; pure NumPy.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Mapping

import numpy as np

#: The probability that a Gaussian error lies inside ±2σ (SPEC §7's 95.4 %).
P_INSIDE = math.erf(2 / math.sqrt(2))


def binomial_band(n: int, p: float = P_INSIDE, level: float = 0.95) -> tuple[int, int]:
    """The central ``level`` band [lo, hi] of a Binomial(n, p) count, exact (from its pmf):
    the smallest counts whose CDF reaches (1 − level)/2 and (1 + level)/2."""
    k = np.arange(n + 1)
    logpmf = (math.lgamma(n + 1) - np.array([math.lgamma(i + 1) + math.lgamma(n - i + 1) for i in k])
              + k * math.log(p) + (n - k) * math.log1p(-p))  # fmt: skip
    cdf = np.cumsum(np.exp(logpmf))
    tail = (1 - level) / 2
    return int(np.searchsorted(cdf, tail)), int(np.searchsorted(cdf, 1 - tail))


def std_range(k: int, level: float = 0.95) -> tuple[float, float]:
    """The central ``level`` range of the std (ddof 0) of ``k`` standard normal draws,
    $\\sqrt{\\chi^2_{k-1}/k}$, the χ² quantiles by Wilson–Hilferty: the range's relative error
    is below 1e-3 for k ≥ 20 and 2e-4 at k = 50 (tests/test_coverage.py, against SciPy)."""
    if k < 2:
        raise ValueError(f"the std of error/σ needs at least 2 seeds, got {k}")
    nu, tail = k - 1, (1 - level) / 2

    def chi2(q: float) -> float:
        z = statistics.NormalDist().inv_cdf(q)
        return nu * (1 - 2 / (9 * nu) + z * math.sqrt(2 / (9 * nu))) ** 3

    return math.sqrt(chi2(tail) / k), math.sqrt(chi2(1 - tail) / k)


def judge(errors: Mapping[str, np.ndarray], sigmas: Mapping[str, np.ndarray],
          level: float = 0.95) -> dict:  # fmt: skip
    """SPEC §7's judgement of the error bars from ``errors[name]`` and ``sigmas[name]``, one
    entry per seed (every parameter with the same number of seeds).

    Returns ``inside`` (per parameter, seeds with |error| ≤ 2σ), ``z_std`` (per parameter, the
    std of error/σ), ``seeds``, ``pooled_inside``, ``pooled_n``, ``band`` (the binomial band of
    the pooled count), ``pooled_ok``, ``z_std_range`` (the range of one parameter's std),
    ``z_std_outside`` (the names outside it) and ``expected_outside`` (their expected number
    under exact bars)."""
    names = list(errors)
    e = {n: np.asarray(errors[n], float) for n in names}
    s = {n: np.asarray(sigmas[n], float) for n in names}
    (k,) = {v.size for v in e.values()} | {v.size for v in s.values()}
    inside = {n: int(np.sum(np.abs(e[n]) <= 2 * s[n])) for n in names}
    z_std = {n: float(np.std(e[n] / s[n])) for n in names}
    n_all = k * len(names)
    lo, hi = binomial_band(n_all, level=level)
    zlo, zhi = std_range(k, level)
    pooled = sum(inside.values())
    return dict(inside=inside, z_std=z_std, seeds=k, pooled_inside=pooled, pooled_n=n_all,
                band=[lo, hi], pooled_ok=lo <= pooled <= hi, z_std_range=[zlo, zhi],
                z_std_outside=sorted(n for n, v in z_std.items() if not zlo <= v <= zhi),
                expected_outside=(1 - level) * len(names))  # fmt: skip


def lines(verdict: dict) -> list[str]:
    """Two lines that say the verdict of ``judge``."""
    v, n = verdict, verdict["pooled_n"]
    lo, hi = v["band"]
    zlo, zhi = v["z_std_range"]
    z = v["z_std"].values()
    out = v["z_std_outside"]
    return [
        f"inside 2σ pooled over {len(v['inside'])} parameters x {v['seeds']} seeds: "
        f"{v['pooled_inside']}/{n} = {v['pooled_inside'] / n:.1%}; binomial 95 % band around "
        f"{P_INSIDE:.1%}: {lo}-{hi} ({lo / n:.1%}-{hi / n:.1%}) -> "
        + ("inside" if v["pooled_ok"] else "OUTSIDE"),
        f"std of error/σ per parameter {min(z):.2f}-{max(z):.2f}; its 95 % range for "
        f"{v['seeds']} seeds {zlo:.2f}-{zhi:.2f}; outside it: {len(out)} of {len(v['z_std'])} "
        f"({', '.join(out) or 'none'}; {v['expected_outside']:.1f} expected by chance)",
    ]
