"""Physical parameters of the actuator/object pair and the coefficients of the force model.

SPEC §1. Units: time s, force mN, displacement µm, voltage V. ``p`` in µm/mN, ``d_p`` in µm/V,
``k_ob`` in mN/µm, ``c_ob`` in mN·s/µm, ``alpha2`` in s, ``alpha1``, ``A`` dimensionless,
``B``, ``Gamma`` in 1/V.
"""

from __future__ import annotations

import warnings

import jax.numpy as jnp
import numpy as np
from jax import Array

from piezojax._pytree import pytree_dataclass

PHYSICAL_NAMES = ("alpha1", "alpha2", "d_p", "p", "c_ob", "k_ob", "A", "B", "Gamma")


@pytree_dataclass
class PlantParams:
    r"""The nine physical parameters of SPEC §1.

    Actuator $\alpha_2 \rho' + \alpha_1 \rho = d_p u - h - p F$, Bouc-Wen
    $h' = A u' - B |u'| h - \Gamma u' |h|$, object $c_{ob} \rho' + k_{ob} \rho = F$.
    """

    alpha1: Array
    alpha2: Array
    d_p: Array
    p: Array
    c_ob: Array
    k_ob: Array
    A: Array
    B: Array
    Gamma: Array

    @classmethod
    def create(cls, dtype=None, **values) -> PlantParams:
        """Build from floats, converting each to an array of ``dtype`` (default: JAX's float)."""
        missing = [n for n in PHYSICAL_NAMES if n not in values]
        unknown = [n for n in values if n not in PHYSICAL_NAMES]
        if missing or unknown:
            raise ValueError(f"PlantParams: missing {missing}, unknown {unknown}")
        return cls(**{n: jnp.asarray(values[n], dtype=dtype) for n in PHYSICAL_NAMES})

    def as_dict(self) -> dict[str, float]:
        return {n: float(getattr(self, n)) for n in PHYSICAL_NAMES}


@pytree_dataclass
class ForceCoefficients:
    r"""$f' = -a_1 f + a_2 u' + a_3 u - a_4 h' - a_5 h + \delta$ (SPEC §1), plus the Bouc-Wen
    coefficients that the force model needs ($A$, $B$, $\Gamma$)."""

    a1: Array
    a2: Array
    a3: Array
    a4: Array
    a5: Array
    A: Array
    B: Array
    Gamma: Array


@pytree_dataclass
class GeneralizedPlantParams:
    r"""A plant beyond the classical law: the nine parameters of ``PlantParams`` plus
    the Bouc-Wen exponent ``n`` [-] and the quadratic (asymmetric) input term ``d2`` [µm/V²]:

    $\alpha_2 \rho' + \alpha_1 \rho = d_p u + d_2 u^2 - h - p F$,
    $h' = A u' - B |u'|\,|h|^{n-1} h - \Gamma u' |h|^n$ ($B$, $\Gamma$ in µm$^{1-n}$/V),
    object $c_{ob} \rho' + k_{ob} \rho = F$.

    Used as ``LoopParams.plant``, ``force_coefficients`` maps it to
    ``GeneralizedForceCoefficients`` and ``plant.hysteresis_rate``/``plant.force_rate``
    dispatch on that type; with ``n = 1``, ``d2 = 0`` the closed loop is the classical one bit
    for bit. The classical ``PlantParams`` path is untouched.
    """

    alpha1: Array
    alpha2: Array
    d_p: Array
    p: Array
    c_ob: Array
    k_ob: Array
    A: Array
    B: Array
    Gamma: Array
    n: Array
    d2: Array

    @classmethod
    def create(cls, dtype=None, *, n=1.0, d2=0.0, **values) -> GeneralizedPlantParams:
        """Build from floats (the nine names of ``PHYSICAL_NAMES``, and ``n``, ``d2``)."""
        base = PlantParams.create(dtype=dtype, **values)
        return cls.from_plant(base, n=n, d2=d2)

    @classmethod
    def from_plant(cls, P: PlantParams, n=1.0, d2=0.0) -> GeneralizedPlantParams:
        """The classical plant ``P`` with exponent ``n`` and quadratic term ``d2`` added."""
        dtype = jnp.result_type(P.A)
        extra = dict(n=jnp.asarray(n, dtype=dtype), d2=jnp.asarray(d2, dtype=dtype))
        return cls(**{k: getattr(P, k) for k in PHYSICAL_NAMES}, **extra)

    def as_dict(self) -> dict[str, float]:
        return {n: float(getattr(self, n)) for n in (*PHYSICAL_NAMES, "n", "d2")}

    def force_coefficients(self) -> GeneralizedForceCoefficients:
        """The classical $a_1 \\ldots a_5$, $A$, $B$, $\\Gamma$ of the nine parameters, and
        ``n``, ``d2``."""
        c = force_coefficients(PlantParams(**{k: getattr(self, k) for k in PHYSICAL_NAMES}))
        return GeneralizedForceCoefficients(**vars(c), n=self.n, d2=self.d2)


@pytree_dataclass
class GeneralizedForceCoefficients:
    r"""``ForceCoefficients`` of a ``GeneralizedPlantParams`` plant, plus its ``n`` and ``d2``:

    $f' = -a_1 f + a_2 u' + a_3 u - a_4 h' - a_5 h + \delta + d_2 (2 a_4 u u' + a_5 u^2)$
    (the object operator $c_{ob} \frac{d}{dt} + k_{ob}$ applied to $d_2 u^2$, divided by $e_2$).
    """

    a1: Array
    a2: Array
    a3: Array
    a4: Array
    a5: Array
    A: Array
    B: Array
    Gamma: Array
    n: Array
    d2: Array


def contact_coefficients(alpha1, tau, p, c_ob, k_ob, d_p) -> dict[str, Array]:
    r"""$a_1 \ldots a_5$ of the force equation in contact (SPEC §1; the letter's
    $a_2 = f_2^2/e_2$, $a_3 = f_1^2/e_2$ are typos, erratum 2), for the actuator
    $\tau \rho' + \alpha_1 \rho = d_p u - h - p F$ against the object
    $c_{ob} \rho' + k_{ob} \rho = F$ ($\tau$ is $\alpha_2$ for the letter's plant, the output
    pole's time constant for ``drive_plants``):

    $e_2 = \tau + p c_{ob}$, $e_1 = \alpha_1 + p k_{ob}$, $a_1 = e_1/e_2$,
    $a_2 = d_p c_{ob}/e_2$, $a_3 = d_p k_{ob}/e_2$, $a_4 = c_{ob}/e_2$, $a_5 = k_{ob}/e_2$.
    """
    e2 = tau + p * c_ob
    e1 = alpha1 + p * k_ob
    return dict(a1=e1 / e2, a2=d_p * c_ob / e2, a3=d_p * k_ob / e2, a4=c_ob / e2, a5=k_ob / e2)


def force_coefficients(P: PlantParams) -> ForceCoefficients:
    r"""$a_1 \ldots a_5$ from the physical parameters (``contact_coefficients`` with
    $\tau = \alpha_2$; SPEC §1, erratum 2), and the Bouc-Wen $A$, $B$, $\Gamma$.

    A ``GeneralizedPlantParams`` gives ``GeneralizedForceCoefficients`` (the same $a_i$, and
    its ``n``, ``d2``).
    """
    if hasattr(P, "force_coefficients"):  # a plant of its own kind (generalized, drive_plants)
        return P.force_coefficients()
    a = contact_coefficients(P.alpha1, P.alpha2, P.p, P.c_ob, P.k_ob, P.d_p)
    return ForceCoefficients(**a, A=P.A, B=P.B, Gamma=P.Gamma)


_COMMON = dict(alpha1=1.0, alpha2=0.001, c_ob=1.0)

#: Supplementary Table I as printed.
TABLE_I: dict[int, dict[str, float]] = {
    1: dict(_COMMON, d_p=1.0773, p=1.3, k_ob=1 / 3.738, A=0.40648, B=0.40648, Gamma=0.00833),
    2: dict(_COMMON, d_p=1.11, p=1.8, k_ob=1 / 1.5, A=0.11, B=0.00841, Gamma=0.0084),
    3: dict(_COMMON, d_p=0.98, p=1.5, k_ob=1 / 2, A=0.108, B=0.0079, Gamma=0.0078),
    4: dict(_COMMON, d_p=1.0773, p=1.3, k_ob=1 / 3.738, A=0.10648, B=0.00843, Gamma=0.00833),
}

#: The published parameter file where it differs from the table (SPEC §1): Figure 7 used these.
PUBLISHED_FILE: dict[int, dict[str, float]] = {
    1: TABLE_I[1],
    2: dict(TABLE_I[2], B=0.0084),
    3: dict(TABLE_I[3], Gamma=0.0079),
    4: TABLE_I[4],
}


def parameter_set(number: int, source: str = "table", dtype=None) -> PlantParams:
    """Parameter set 1-4 of the supplementary Table I (``source="table"``) or of the published
    parameter file (``source="file"``, which reproduces Figure 7 exactly)."""
    tables = {"table": TABLE_I, "file": PUBLISHED_FILE}
    if source not in tables:
        raise ValueError(f"parameter set source must be 'table' or 'file', got {source!r}")
    if number not in TABLE_I:
        raise ValueError(f"parameter set must be 1, 2, 3 or 4, got {number!r}")
    return PlantParams.create(dtype=dtype, **tables[source][number])


def check_plant(P: PlantParams, name: str = "plant") -> None:
    """Raise on parameters outside their physical domain; warn where only a lemma is voided.

    Errors: alpha1, alpha2, c_ob, k_ob, d_p, A must be > 0; p, B must be >= 0 (finite).
    Warning: B <= |Gamma| voids Lemma 5 (h is then not bounded by the lemma), which is a valid
    what-if, not an error (SPEC §1).
    """
    v = {n: np.asarray(getattr(P, n), dtype=float) for n in PHYSICAL_NAMES}
    for n, x in v.items():
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{name}.{n} must be finite, got {x}")
    for n in ("alpha1", "alpha2", "c_ob", "k_ob", "d_p", "A"):
        if np.any(v[n] <= 0):
            raise ValueError(f"{name}.{n} must be > 0, got {v[n]}")
    for n in ("p", "B"):
        if np.any(v[n] < 0):
            raise ValueError(f"{name}.{n} must be >= 0, got {v[n]}")
    if np.any(v["B"] <= np.abs(v["Gamma"])):
        warnings.warn(
            f"{name}: B = {v['B']} <= |Gamma| = {np.abs(v['Gamma'])}: Lemma 5 (B > |Gamma|) "
            "no longer bounds the hysteresis state h",
            stacklevel=2,
        )
