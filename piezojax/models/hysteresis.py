r"""Hysteresis laws beyond the classical Bouc-Wen rate of ``bouc_wen``, one copy each: the
generalized law (exponent $n$), the *loop form* of the classical and generalized laws, and the
play (backlash) operator, exact and smoothed. The identification models
(``piezojax.identify.models``, ``piezojax.identify.hysteresis``) and the closed-loop plants with
internal states (``drive_plants``) are built on these functions. Units: µm, V, s (SPEC §1, §7).

The loop form. With the state $q = A u - h$ (the part of $h$ not proportional to $u$), the
classical law $h' = A u' - B |u'| h - \Gamma u' |h|$ reads

$q' = a |u'| u - B |u'| q + g\,u' \,|u - (B/a)\, q|$,

with $a = A B$, $g = |A|\,\Gamma$ [µm/V²] ($|A|$ because $\Gamma u'|A u - q| =
\Gamma |A|\,u'|u - q/A|$) and $B$ [1/V]; $A = a/B$. It stays regular at the
quadratic-hysteresis limit $B \to 0$ ($A \to \infty$ with $AB$, $A\Gamma$ held), where the
classical parameters run to infinity (SPEC §7).

The smoothed play operator. $z' = \max(u', 0)\,S((u - z - r)/\epsilon) + \min(u', 0)\,S((z - u -
r)/\epsilon)$ with the logistic $S$ in place of the step function (threshold $r$, smoothing
$\epsilon$, both V): an ODE, differentiable in every parameter, which tends to the exact play
operator (``play_operator``) as $\epsilon \to 0$.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike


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
    $h' = A v - B |v|\,|h|^{n-1} h - \Gamma v\,|h|^n$ (``bouc_wen.bouc_wen_rate`` at $n = 1$,
    bit for bit).

    Units: with $h$ in µm and $v$ in V/s, $A$ is µm/V, $B$ and $\Gamma$ are µm$^{1-n}$/V. Finite
    value and gradients (with respect to $h$ and $n$) at $h = 0$, see ``abs_power_m1``.
    """
    w = abs_power_m1(h, n)
    return A * v - B * jnp.abs(v) * (h * w) - Gamma * v * (jnp.abs(h) * w)


def loop_form_rate(q: ArrayLike, u: ArrayLike, v: ArrayLike, a: ArrayLike, g: ArrayLike,
                   B: ArrayLike):  # fmt: skip
    r"""The classical Bouc-Wen law in the loop form $q = A u - h$ (module docstring):
    $q' = a |v| u - B |v| q + g\,v\,|u - (B/a)\,q|$ at voltage $u$ [V] and rate $v = u'$ [V/s],
    with $a = AB$, $g = |A|\Gamma$ [µm/V²], $B$ [1/V]; $q$ and $q'$ in µm and µm/s."""
    av = jnp.abs(v)
    return a * av * u - B * av * q + g * v * jnp.abs(u - (B / a) * q)


def generalized_loop_form_rate(q: ArrayLike, u: ArrayLike, v: ArrayLike, a: ArrayLike,
                               g: ArrayLike, B: ArrayLike, n: ArrayLike, u_ref: float):  # fmt: skip
    r"""The generalized law (exponent $n$) in the loop form, with the normalised distance
    $s = (u - (B/a)\,q)/U$ [-] ($= h/(A U)$) and a fixed reference voltage $U$ = ``u_ref`` [V]
    (a conditioning constant, not a parameter):

    $q' = U\,(a\,|v|\,s|s|^{n-1} + g\,v\,|s|^n)$,

    $a = B_n |A|^{n-1} A\,U^{n-1}$, $g = \Gamma_n |A|^n U^{n-1}$ [µm/V²], $B = a/A$ [1/V]
    ($B_n$, $\Gamma_n$ those of ``generalized_bouc_wen_rate``). At $n = 1$ this is
    ``loop_form_rate``. $|s|^{n-1}$ is ``abs_power_m1`` (double where): value and gradient with
    respect to $n$ stay finite at $s = 0$ ($h = 0$)."""
    s = (u - (B / a) * q) / u_ref
    pw = abs_power_m1(s, n)
    return u_ref * (a * jnp.abs(v) * (s * pw) + g * v * (jnp.abs(s) * pw))


def play_rate(z: ArrayLike, u: ArrayLike, v: ArrayLike, r: ArrayLike, eps: ArrayLike):
    r"""The smoothed play operator's rate $z' = \max(v, 0)\,S((u - z - r)/\epsilon) +
    \min(v, 0)\,S((z - u - r)/\epsilon)$, $S$ the logistic function, at voltage $u$ [V] and rate
    $v = u'$ [V/s], threshold $r$ and smoothing $\epsilon$ [V]; elementwise (vectorised over
    operators when $z$, $r$ are arrays)."""
    up = jax.nn.sigmoid((u - z - r) / eps)
    down = jax.nn.sigmoid((z - u - r) / eps)
    return jnp.maximum(v, 0.0) * up + jnp.minimum(v, 0.0) * down


def play_operator(u: np.ndarray, r: float, z0: float = 0.0) -> np.ndarray:
    r"""The exact play (backlash) operator on samples: $z_k = \min(u_k + r, \max(u_k - r,
    z_{k-1}))$, $z_{-1} = z_0$ (NumPy; exact for an input monotone between samples)."""
    z = np.empty(len(u))
    prev = float(z0)
    for k, uk in enumerate(np.asarray(u, dtype=float)):
        prev = min(uk + r, max(uk - r, prev))
        z[k] = prev
    return z


def play_initial_state(r: ArrayLike, u_turn: ArrayLike, u_start: ArrayLike):
    """The exact play state after the history rest (z = 0 at u = 0) -> u_turn -> u_start (two
    monotone legs) for threshold ``r`` [V]."""
    z1 = jnp.clip(0.0, u_turn - r, u_turn + r)
    return jnp.clip(z1, u_start - r, u_start + r)


__all__ = [
    "abs_power_m1", "generalized_bouc_wen_rate", "generalized_loop_form_rate", "loop_form_rate",
    "play_initial_state", "play_operator", "play_rate",
]  # fmt: skip
