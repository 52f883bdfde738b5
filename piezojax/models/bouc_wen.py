r"""The classical Bouc-Wen law (exponent 1), SPEC §1.

$h' = A v - B |v| h - \Gamma v |h|$ with $v = u'$ (erratum 1: the letter's (4b) writes $|u|$).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax.typing import ArrayLike


def bouc_wen_rate(h: ArrayLike, v: ArrayLike, A: ArrayLike, B: ArrayLike, Gamma: ArrayLike):
    r"""$h' = A v - B |v| h - \Gamma v |h|$; $|\cdot|$ differentiated as $\operatorname{sgn}$ (1 at 0, see ``nonsmooth``)."""
    return A * v - B * jnp.abs(v) * h - Gamma * v * jnp.abs(h)


def abs_power_m1(x: ArrayLike, n: ArrayLike):
    r"""$|x|^{n-1}$ as $\exp((n-1)\log|x|)$, set to 1 at $x = 0$ ("double where").

    The building block of the generalized law: $x|x|^{n-1}$ and $|x|\,|x|^{n-1}$ are then exactly
    0 at $x = 0$ for every $n$, their gradient with respect to $n$ ($x|x|^{n-1}\log|x|$) is
    exactly 0 there instead of $0 \cdot \infty$, and with respect to $x$ it is $|x|^{n-1}$ (1 at
    0; the true derivative $n|x|^{n-1}$ is infinite at 0 for $n < 1$). At $n = 1$ the factor is
    exactly 1.0, so the generalized law reproduces the classical one bit for bit.
    """
    ax = jnp.abs(x)
    zero = ax == 0
    safe = jnp.where(zero, jnp.ones_like(ax), ax)
    return jnp.where(zero, jnp.ones_like(ax), jnp.exp((n - 1) * jnp.log(safe)))


def generalized_bouc_wen_rate(
    h: ArrayLike, v: ArrayLike, A: ArrayLike, B: ArrayLike, Gamma: ArrayLike, n: ArrayLike
):
    r"""The Bouc-Wen law with exponent $n > 0$:
    $h' = A v - B |v|\,|h|^{n-1} h - \Gamma v\,|h|^n$ (``bouc_wen_rate`` at $n = 1$, bit for bit).

    Units: with $h$ in µm and $v$ in V/s, $A$ is µm/V, $B$ and $\Gamma$ are µm$^{1-n}$/V. Finite
    value and gradients (with respect to $h$ and $n$) at $h = 0$, see ``abs_power_m1``.
    """
    w = abs_power_m1(h, n)
    return A * v - B * jnp.abs(v) * (h * w) - Gamma * v * (jnp.abs(h) * w)
