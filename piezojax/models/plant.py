r"""The force model of the actuator in contact with the deformable object, SPEC §1.

$f' = -a_1 f + a_2 v + a_3 u - a_4 h' - a_5 h + \delta(t)$, $h' = $ Bouc-Wen$(h, v)$, $u' = v$.

A plant built from ``params.GeneralizedPlantParams`` (coefficients of type
``GeneralizedForceCoefficients``) uses the generalized law with exponent $n$ and the quadratic
input term $d_2$ instead; the dispatch is on the Python type, at trace time.
"""

from __future__ import annotations

from jax.typing import ArrayLike

from piezojax.models.bouc_wen import bouc_wen_rate
from piezojax.models.hysteresis import generalized_bouc_wen_rate
from piezojax.models.params import ForceCoefficients, GeneralizedForceCoefficients


def hysteresis_rate(c: ForceCoefficients, h: ArrayLike, v: ArrayLike):
    """$h'$ of the Bouc-Wen law with the coefficients' $A$, $B$, $\\Gamma$ (and exponent $n$ for
    ``GeneralizedForceCoefficients``)."""
    if isinstance(c, GeneralizedForceCoefficients):
        return generalized_bouc_wen_rate(h, v, c.A, c.B, c.Gamma, c.n)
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
    clipped $h'$ of the published model (SPEC §5) or the exact one. For
    ``GeneralizedForceCoefficients`` the quadratic input term $d_2 (2 a_4 u v + a_5 u^2)$ is
    added (exactly 0.0 at $d_2 = 0$).
    """
    rate = -c.a1 * f + c.a2 * v + c.a3 * u - c.a4 * h_rate - c.a5 * h + delta
    if isinstance(c, GeneralizedForceCoefficients):
        rate = rate + c.d2 * (2.0 * c.a4 * u * v + c.a5 * u * u)
    return rate
