r"""The non-smooth primitives of the closed loop, each with its gradient convention.

Everything that has a kink or a singularity lives here so that its derivative is defined in one
place and tested once (``tests/test_nonsmooth.py``):

- $|x|$: ``jnp.abs``; JAX differentiates it as $\operatorname{sgn}(x)$ away from 0 and gives 1
  at $x = 0$ (jax 0.10): a valid subgradient, always finite.
- the saturation $\sigma_{L,M}$ of SPEC §3: $C^1$, derivative 1 on $|s| \le L$ and
  $\operatorname{sech}^2(c(|s| - L))$ outside; both branches are finite everywhere, so a plain
  ``where`` is NaN-safe.
- the barrier ratio $e/(l^2 - e^2)$: singular at $|e| = l$; computed with the "double where" trick
  so that neither the value nor the gradient is ever NaN; the violation is reported separately.
- the ±100 clip of the published model: derivative 1 inside, 0 outside, 1/2 exactly at the
  bound (JAX's convention for ties).
- the sign of the sliding-mode baseline, optionally smoothed to $\tanh(s/\epsilon)$.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax.typing import ArrayLike

#: Smallest |l^2 - e^2| used in the barrier ratio, relative to l^2 (keeps it finite at |e| = l).
BARRIER_FLOOR = 1e-12


def saturation(s: ArrayLike, L: ArrayLike, M: ArrayLike) -> jnp.ndarray:
    r"""The saturation $\sigma$ of SPEC §3 for $M > L > 0$.

    $\sigma(s) = s$ for $|s| \le L$, else $\operatorname{sgn}(s)\,(L + \tanh(c(|s| - L))/c)$ with
    $c = \pi / (2 (M - L))$. Odd, $C^1$, non-decreasing, bounded by $L + 2(M - L)/\pi < M$.
    (The supplement's text writes arctan; the published files, and this function, use tanh.)
    """
    c = jnp.pi / (2.0 * (M - L))
    a = jnp.abs(s)
    outside = jnp.sign(s) * (L + jnp.tanh(c * (a - L)) / c)
    return jnp.where(a <= L, s, outside)


def barrier_gap(e: ArrayLike, l: ArrayLike) -> jnp.ndarray:
    """$l^2 - e^2$, positive exactly while the error is inside the barrier."""
    return l * l - e * e


def barrier_ratio(e: ArrayLike, l: ArrayLike) -> jnp.ndarray:
    r"""$e / (l^2 - e^2)$ without NaN or inf in the value or the gradient.

    Where $|l^2 - e^2| < $ ``BARRIER_FLOOR`` $\cdot l^2$ the denominator is replaced by that floor
    (with the sign of the gap), through a double ``where`` so that the discarded branch cannot
    put NaN into a gradient. Past the barrier ($|e| > l$) the formula is evaluated as written,
    which flips the sign of the term; whoever calls it must report the violation.
    """
    gap = barrier_gap(e, l)
    floor = BARRIER_FLOOR * l * l
    small = jnp.abs(gap) < floor
    safe_gap = jnp.where(small, jnp.where(gap < 0, -floor, floor), gap)
    return e / safe_gap


def clip(x: ArrayLike, limit: ArrayLike) -> jnp.ndarray:
    """Clip to $[-\\text{limit}, \\text{limit}]$ (the published model's ±100 rate limiters)."""
    return jnp.clip(x, -limit, limit)


def sign(s: ArrayLike, eps: ArrayLike = 0.0) -> jnp.ndarray:
    r"""$\operatorname{sgn}(s)$, or $\tanh(s/\epsilon)$ when $\epsilon > 0$ (for tuning only).

    The exact sign has zero derivative almost everywhere; the smoothed one lets a gradient reach
    the gains of the sliding-mode baseline. NaN-safe at $\epsilon = 0$ (double where).
    """
    smooth = eps > 0
    safe_eps = jnp.where(smooth, eps, 1.0)
    return jnp.where(smooth, jnp.tanh(s / safe_eps), jnp.sign(s))
