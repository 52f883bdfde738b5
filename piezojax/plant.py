r"""The force model of the actuator in contact with the deformable object, SPEC §1.

$f' = -a_1 f + a_2 v + a_3 u - a_4 h' - a_5 h + \delta(t)$, $h' = $ Bouc-Wen$(h, v)$, $u' = v$.
"""

from __future__ import annotations

from jax.typing import ArrayLike

from .bouc_wen import bouc_wen_rate
from .params import ForceCoefficients


def hysteresis_rate(c: ForceCoefficients, h: ArrayLike, v: ArrayLike):
    """$h'$ of the Bouc-Wen law with the coefficients' $A$, $B$, $\\Gamma$."""
    return bouc_wen_rate(h, v, c.A, c.B, c.Gamma)


def force_rate(
    c: ForceCoefficients,
    f: ArrayLike,
    u: ArrayLike,
    v: ArrayLike,
    h_rate: ArrayLike,
    h: ArrayLike,
    delta: ArrayLike,
):
    r"""$f' = -a_1 f + a_2 v + a_3 u - a_4 h' - a_5 h + \delta$ [mN/s].

    ``h_rate`` is passed in rather than computed so that the closed loop can feed the delayed,
    clipped $h'$ of the published model (SPEC §5) or the exact one.
    """
    return -c.a1 * f + c.a2 * v + c.a3 * u - c.a4 * h_rate - c.a5 * h + delta
