r"""The classical Bouc-Wen law (exponent 1), SPEC §1.

$h' = A v - B |v| h - \Gamma v |h|$ with $v = u'$ (erratum 1: the letter's (4b) writes $|u|$).
The generalized law (exponent $n$), the loop form and the play operator are in ``hysteresis``.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax.typing import ArrayLike


def bouc_wen_rate(h: ArrayLike, v: ArrayLike, A: ArrayLike, B: ArrayLike, Gamma: ArrayLike):
    r"""$h' = A v - B |v| h - \Gamma v |h|$; $|\cdot|$ differentiated as $\operatorname{sgn}$ (1 at 0, see ``nonsmooth``)."""
    return A * v - B * jnp.abs(v) * h - Gamma * v * jnp.abs(h)
