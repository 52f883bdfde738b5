r"""Scenario draws around a true plant that is not the classical ``PlantParams``: the plant of a
displacement-family fit (``identify.plant``: ``GeneralizedPlantParams`` of a generalized or
asymmetric Bouc-Wen fit, or a drive plant of ``models.drive_plants``), SPEC §1.

**Its parameters** (``plant_parameters``): the plant's pytree fields, in their declared order,
whose values are floating-point arrays, less the initial values of its internal states
(``STATE_FIELDS``: they say where the actuator starts, not what it is). Static fields are
metadata, not leaves, and integer fields are not parameters. The classical plant's are the nine
``PHYSICAL_NAMES``. A vector parameter (a Prandtl–Ishlinskii plant's ``weights`` [µm/V] and
``thresholds`` [V]) is perturbed element by element, each element by its own factor.

**Its draws** (``FittedPlantUncertainty``, ``perturb``): each element of each parameter in
``names`` times $1 + r\,U(-1, 1)$, $r$ = ``relative``, the variates from one
``uniform(key, (m,))`` call over the m elements of *all* the plant's parameters in their order
(so that a parameter's factor does not depend on which others are perturbed, as for the
classical plant in ``scenarios.draw_plant``); with $r = 0$ the plant is kept as it is. Table I
``sets`` are values of the classical plant and ``model_follows_set`` would hand the observer a
plant it does not assume (SPEC §2-3): both are refused.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from piezojax._pytree import replace
from piezojax.models.params import PHYSICAL_NAMES, PlantParams

#: Fields of a plant that hold the initial values of its internal states, not parameters.
STATE_FIELDS = ("x0", "z0")


def is_classical(P) -> bool:
    """Whether ``P`` is the classical ``PlantParams`` (the nine parameters of SPEC §1)."""
    return type(P) is PlantParams


def plant_parameters(P) -> tuple[str, ...]:
    """The names of plant ``P``'s parameters (module docstring): ``PHYSICAL_NAMES`` for the
    classical plant, else its floating-point data fields less ``STATE_FIELDS``."""
    if is_classical(P):
        return PHYSICAL_NAMES
    return tuple(
        f.name
        for f in dataclasses.fields(P)
        if not f.metadata.get("static")
        and f.name not in STATE_FIELDS
        and jnp.issubdtype(jnp.result_type(getattr(P, f.name)), jnp.floating)
    )


def plant_dtype(P):
    """The floating-point dtype of plant ``P``: its ``A`` for the classical plant (what the loop
    reads), else its compliance ``p`` (every plant has one)."""
    return jnp.result_type(P.A if is_classical(P) else P.p)


@dataclasses.dataclass(frozen=True)
class FittedPlantUncertainty:
    r"""The plant uncertainty of a plant that is not the classical one (module docstring):
    ``relative`` $r \in [0, 1)$, ``names`` (the parameters perturbed; ``create`` defaults them
    to all), ``parameters`` (the plant's, ``plant_parameters``) and ``plant`` (its type's name,
    for messages). It reads as a ``scenarios.PlantUncertainty`` without sets (``sets``,
    ``source``, ``model_follows_set`` are fixed) in a ``ScenarioDistribution``."""

    relative: float = 0.0
    names: tuple[str, ...] = ()
    parameters: tuple[str, ...] = ()
    plant: str = "plant"

    sets = ()
    source = "table"
    model_follows_set = False

    def __post_init__(self):
        if not (math.isfinite(self.relative) and 0.0 <= self.relative < 1.0):
            raise ValueError(f"plant uncertainty must be in [0, 1), got {self.relative!r}")
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "parameters", tuple(self.parameters))
        unknown = [n for n in self.names if n not in self.parameters]
        if unknown:
            raise ValueError(
                f"unknown plant parameters {unknown} for the {self.plant} plant; its parameters "
                f"are {', '.join(self.parameters)}"
            )

    @classmethod
    def create(cls, P, relative: float = 0.0, names=None, *, sets=(),
               model_follows_set: bool = False) -> FittedPlantUncertainty:  # fmt: skip
        """The uncertainty of plant ``P``'s own parameters ``names`` (``None``: all of them);
        ``ValueError`` with one line for ``sets`` or ``model_follows_set`` (module docstring)."""
        kind = type(P).__name__
        if tuple(sets):
            raise ValueError(
                f"plant sets {tuple(sets)} draw Table I sets of the classical plant, but the true "
                f"plant is a {kind} (from its fit): drop 'sets' and perturb the fitted plant "
                "with 'uncertainty' (and 'names')"
            )
        if model_follows_set:
            raise ValueError(
                f"plant model_follows_set would make the observer and controller assume the "
                f"{kind} plant, but they assume the classical Bouc-Wen plant (SPEC §2-3): drop "
                "'model_follows_set'"
            )
        have = plant_parameters(P)
        return cls(float(relative), have if names is None else tuple(names), have, kind)

    @classmethod
    def of(cls, unc, P) -> FittedPlantUncertainty:
        """A ``scenarios.PlantUncertainty`` ``unc`` read for plant ``P``: its default ``names``
        (``PHYSICAL_NAMES``, every parameter of the classical plant) stand for every parameter
        of ``P``, other names must be ``P``'s. ``unc`` itself if it is already one (checked
        against ``P``)."""
        if isinstance(unc, cls):
            if unc.parameters != plant_parameters(P):
                raise ValueError(
                    f"this plant uncertainty was made for a {unc.plant} plant with parameters "
                    f"{unc.parameters}, not for a {type(P).__name__} plant"
                )
            return unc
        names = None if tuple(unc.names) == PHYSICAL_NAMES else unc.names
        return cls.create(P, unc.relative, names, sets=unc.sets,
                          model_follows_set=unc.model_follows_set)  # fmt: skip


def perturb(key: Array, P, names: tuple[str, ...], relative: float):
    r"""Plant ``P`` with each element of each parameter in ``names`` multiplied by
    $1 + r\,U(-1, 1)$, $r$ = ``relative`` (module docstring: one uniform call over all of the
    plant's parameter elements, in order). Pure and traceable; the other fields are ``P``'s."""
    have = plant_parameters(P)
    sizes = [int(np.prod(jnp.shape(getattr(P, n)), dtype=np.int64)) for n in have]
    u = jax.random.uniform(key, (sum(sizes),), plant_dtype(P))
    out, i = {}, 0
    for n, m in zip(have, sizes, strict=True):
        if n in names:
            x = jnp.asarray(getattr(P, n))
            factor = 1.0 + relative * (2.0 * u[i : i + m] - 1.0)
            out[n] = (x * factor.reshape(jnp.shape(x))).astype(x.dtype)
        i += m
    return replace(P, **out)


def draw_fitted_plant(key: Array, unc, P):
    """The true plant of one scenario around plant ``P`` (not the classical one) under ``unc``
    (a ``PlantUncertainty`` or ``FittedPlantUncertainty``, read by ``FittedPlantUncertainty.of``):
    ``P`` itself when ``relative`` is 0, else ``perturb``."""
    unc = FittedPlantUncertainty.of(unc, P)
    if unc.relative == 0.0 or not unc.names:
        return P
    return perturb(key, P, unc.names, unc.relative)
