r"""The force controllers: the barrier-Lyapunov saturated law and the two baselines (SPEC §3).

All laws design $v = u'$ [V/s] and share the feed-forward
$\mathrm{ff} = a_1 f - a_3 u + a_4 \hat h' + a_5 \hat h + f^{d\prime}(t)$, in which $f$ is the
measured force (erratum 5), $\hat h'$ not $\hat h$ (erratum 3), and $f^{d\prime}$ is fed forward
(erratum 4). Which signal stands for "u", $h$, $h'$ and $\delta$ is the closed loop's business
(estimates or true values, the voltage or the published model's mis-wired $h'$): see
``piezojax.sim.loop``.

- ``blf`` (Theorem 3, output feedback):
  $v = \frac{1}{a_2}[-\sigma_1((l^2 - e^2) k_1 e) - \sigma_2(k_2 e/(l^2 - e^2)) + \mathrm{ff}
  - \hat\delta]$
- ``blf_full_state`` (Theorem 2): the same with the true $h$, $h'$, $\delta$.
- ``pi_ff``: $v = \frac{1}{a_2}[-k_p e - k_i \int e + \mathrm{ff}]$
- ``smc_ff``: $v = \frac{1}{a_2}[-\bar\beta\,\mathrm{sgn}(e + \bar\alpha \int e) + \mathrm{ff}]$
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import Array

from piezojax._pytree import pytree_dataclass, static_field
from piezojax.models import nonsmooth
from piezojax.models.params import ForceCoefficients

CONTROLLER_KINDS = ("blf", "blf_full_state", "pi_ff", "smc_ff")
FEEDBACKS = ("measured", "estimate")
GAIN_NAMES = ("l", "k1", "k2", "L1", "M1", "L2", "M2", "k_p", "k_i", "beta", "alpha", "sign_eps")

#: Published gains (SPEC §3). ``sign_eps`` = 0 is the exact sign of the sliding-mode law.
NOMINAL_GAINS = dict(
    l=0.65, k1=120.0, k2=100.0, L1=7.0, M1=7.1, L2=15.0, M2=16.0,
    k_p=20.0, k_i=1.3, beta=12.5, alpha=8.0, sign_eps=0.0,
)  # fmt: skip


@pytree_dataclass
class ControllerGains:
    r"""Gains of every law (only those of ``kind`` are read); ``kind`` is static.

    ``l`` [mN] barrier half-width; ``k1`` [1/(mN²·s)], ``k2`` [mN/s]; ``L1 < M1``, ``L2 < M2``
    [mN/s] saturation corners and bounds; ``k_p`` [1/s], ``k_i`` [1/s²]; ``beta`` [mN/s],
    ``alpha`` [1/s]; ``sign_eps`` [mN] smoothing of the sliding-mode sign (0 = exact).
    ``feedback`` (static): "measured" uses the measured f in e and in $a_1 f$ (as the published
    files do); "estimate" uses $\hat f$ instead, as the letter's (36) is printed (erratum 5).
    """

    l: Array
    k1: Array
    k2: Array
    L1: Array
    M1: Array
    L2: Array
    M2: Array
    k_p: Array
    k_i: Array
    beta: Array
    alpha: Array
    sign_eps: Array
    kind: str = static_field(default="blf")
    feedback: str = static_field(default="measured")

    @classmethod
    def create(
        cls, kind: str = "blf", feedback: str = "measured", dtype=None, **gains
    ) -> ControllerGains:
        if kind not in CONTROLLER_KINDS:
            raise ValueError(f"controller kind must be one of {CONTROLLER_KINDS}, got {kind!r}")
        if feedback not in FEEDBACKS:
            raise ValueError(f"controller feedback must be one of {FEEDBACKS}, got {feedback!r}")
        unknown = set(gains) - set(GAIN_NAMES)
        if unknown:
            raise ValueError(f"unknown controller gains {sorted(unknown)}")
        values = dict(NOMINAL_GAINS, **gains)
        arrays = {n: jnp.asarray(values[n], dtype=dtype) for n in GAIN_NAMES}
        return cls(**arrays, kind=kind, feedback=feedback)


def check_controller(g: ControllerGains, name: str = "controller") -> None:
    """Raise on gains outside their domain: all gains >= 0, l, L1, L2 > 0, M1 > L1, M2 > L2."""
    v = {n: np.asarray(getattr(g, n), dtype=float) for n in GAIN_NAMES}
    for n, x in v.items():
        if not np.all(np.isfinite(x)) or np.any(x < 0):
            raise ValueError(f"{name}.{n} must be a finite number >= 0, got {x}")
    for n in ("l", "L1", "L2"):
        if np.any(v[n] <= 0):
            raise ValueError(f"{name}.{n} must be > 0, got {v[n]}")
    for L, M in (("L1", "M1"), ("L2", "M2")):
        if np.any(v[M] <= v[L]):
            raise ValueError(
                f"{name}: {M} = {v[M]} must be > {L} = {v[L]} (saturation needs M > L)"
            )


def control_law(
    g: ControllerGains,
    c: ForceCoefficients,
    *,
    e: Array,
    f: Array,
    u: Array,
    h: Array,
    h_rate: Array,
    delta: Array,
    f_ref_rate: Array,
    int_e: Array,
) -> tuple[Array, dict[str, Array]]:
    """$v$ of the law ``g.kind`` and the saturations' arguments and outputs.

    Returns ``(v, aux)`` with ``aux`` = ``sigma1_arg`` ($-k_1 e (l^2 - e^2)$), ``sigma1``
    ($-\\sigma_1(k_1 e (l^2 - e^2))$), ``sigma2_arg`` ($-k_2 e/(l^2 - e^2)$), ``sigma2``, signed as the
    letter's Figure 4 plots them (zero for the baselines).
    """
    ff = c.a1 * f - c.a3 * u + c.a4 * h_rate + c.a5 * h + f_ref_rate
    zero = jnp.zeros_like(e)
    aux = dict(sigma1_arg=zero, sigma1=zero, sigma2_arg=zero, sigma2=zero)
    if g.kind in ("blf", "blf_full_state"):
        arg1 = -nonsmooth.barrier_gap(e, g.l) * g.k1 * e
        arg2 = -g.k2 * nonsmooth.barrier_ratio(e, g.l)
        s1 = nonsmooth.saturation(arg1, g.L1, g.M1)
        s2 = nonsmooth.saturation(arg2, g.L2, g.M2)
        aux = dict(sigma1_arg=arg1, sigma1=s1, sigma2_arg=arg2, sigma2=s2)
        return (s1 + s2 + ff - delta) / c.a2, aux
    if g.kind == "pi_ff":
        return (-g.k_p * e - g.k_i * int_e + ff) / c.a2, aux
    if g.kind == "smc_ff":
        return (-g.beta * nonsmooth.sign(e + g.alpha * int_e, g.sign_eps) + ff) / c.a2, aux
    raise ValueError(f"unknown controller kind {g.kind!r}")
