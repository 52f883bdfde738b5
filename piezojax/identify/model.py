r"""What the identification engine fits and how: a :class:`Model` (a state-space model given
by its functions), its parameters' :class:`ParamSpec` (guess, bounds, fixed, scale) and the
optimiser's :class:`FitOptions`. Nothing here knows the physics (``piezojax.identify.models``
holds the project's instances).

Parameters are free or fixed, with bounds, and are optimised in an unconstrained, scaled
coordinate $z$ (dynamax's ``to_unconstrained``): $x = l + (u - l)\,\sigma(z)$ with both bounds,
$x = l + r e^{z}$ with a lower bound only ($r = x_0 - l$, so that a parameter's relative change is
what $z$ measures, and $A = 5\cdot10^4$ beside $c = 10$ is as well conditioned as two numbers of
the same size), $x = u - r e^{z}$ with an upper bound only, and $x = x_0 + s z$ without bounds
($s$ = ``scale``, default $|x_0|$). Initial-state parameters (``Model.initial_names``) take one
value per record.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

inf = math.inf

#: How the input is known between samples (a property of the model and its data).
INPUT_SAMPLINGS = ("zoh", "linear", "fourier")


class FitError(ValueError):
    """A fit that cannot be set up (bad spec, bad records); the message names the culprit."""


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """One parameter: initial guess ``value``, bounds ``[lower, upper]`` (``±inf`` for none),
    ``fixed`` (held at ``value``) and ``scale`` (the step of an unbounded parameter's
    unconstrained coordinate; default $|$value$|$, or 1 at 0)."""

    name: str
    value: float
    lower: float = -inf
    upper: float = inf
    fixed: bool = False
    scale: float | None = None

    def check(self) -> None:
        """Raise :class:`FitError` on bounds that exclude the guess or are not ordered."""
        v, lo, hi = self.value, self.lower, self.upper
        if not all(isinstance(x, (int, float)) for x in (v, lo, hi)) or not math.isfinite(v):
            raise FitError(f"parameter '{self.name}': value and bounds must be numbers, got "
                           f"value={v!r}, lower={lo!r}, upper={hi!r}")  # fmt: skip
        if math.isnan(lo) or math.isnan(hi) or lo >= hi:
            raise FitError(f"parameter '{self.name}': bounds [{lo}, {hi}] must have lower < upper")
        if self.fixed:
            if not lo <= v <= hi:
                raise FitError(f"parameter '{self.name}': fixed value {v} outside its bounds "
                               f"[{lo}, {hi}]")  # fmt: skip
        elif not lo < v < hi:
            raise FitError(f"parameter '{self.name}': initial guess {v} is not strictly inside its "
                           f"bounds [{lo}, {hi}]")  # fmt: skip
        if self.scale is not None and not (math.isfinite(self.scale) and self.scale > 0):
            raise FitError(f"parameter '{self.name}': scale must be > 0, got {self.scale}")

    def to_unconstrained(self, x):
        """$z$ of a physical value $x$ (NumPy or JAX)."""
        lo, hi, x0 = self.lower, self.upper, self.value
        xp = jnp if isinstance(x, jax.Array) else np
        if math.isfinite(lo) and math.isfinite(hi):
            q = (x - lo) / (hi - lo)
            return xp.log(q) - xp.log1p(-q)
        if math.isfinite(lo):
            return xp.log((x - lo) / (x0 - lo))
        if math.isfinite(hi):
            return xp.log((hi - x) / (hi - x0))
        return (x - x0) / self._scale()

    def from_unconstrained(self, z):
        """The physical value of $z$ (JAX)."""
        lo, hi, x0 = self.lower, self.upper, self.value
        if math.isfinite(lo) and math.isfinite(hi):
            return lo + (hi - lo) * jax.nn.sigmoid(z)
        if math.isfinite(lo):
            return lo + (x0 - lo) * jnp.exp(z)
        if math.isfinite(hi):
            return hi - (hi - x0) * jnp.exp(z)
        return x0 + self._scale() * z

    def _scale(self) -> float:
        if self.scale is not None:
            return float(self.scale)
        return abs(self.value) if self.value != 0 else 1.0


@dataclasses.dataclass(frozen=True)
class Model:
    """A model the engine can fit (hashable; not a pytree: it holds functions, not data).

    ``vector_field(p, x, w) -> dx`` with ``p`` a dict of scalar parameters, ``x`` a tuple of
    states and ``w = (u, du)`` the input and its time derivative at one stage time;
    ``initial_state(p) -> x``; ``output(p, x) -> y``. ``param_names`` lists every parameter
    (``initial_names`` among them: one value per record); ``defaults`` is the spec used where a
    configuration says nothing; ``input_sampling`` one of ``INPUT_SAMPLINGS``; ``gauge`` says
    which normalisation makes the parameters unique; ``physical`` (optional) maps the fitted
    parameters to physical ones for reports (no error bars).
    """

    name: str
    param_names: tuple[str, ...]
    initial_names: tuple[str, ...]
    state_names: tuple[str, ...]
    vector_field: Callable[[dict, tuple, tuple], tuple]
    initial_state: Callable[[dict], tuple]
    output: Callable[[dict, tuple], Any]
    input_name: str
    output_name: str
    input_unit: str
    output_unit: str
    input_sampling: str
    defaults: tuple[ParamSpec, ...]
    gauge: str
    #: optional map from the fitted (scalar) parameters to the physical ones, for reports
    physical: Callable[[dict], dict] | None = None

    def default_specs(self) -> dict[str, ParamSpec]:
        return {s.name: s for s in self.defaults}


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """Optimiser and simulation settings of a fit (all hashable)."""

    method: str = "rk4"
    substeps: int = 1
    sampling: str | None = None  # default: the model's
    warmup: float = 0.0  # s excluded from the loss at the start of each record
    warm_start_steps: int = 200
    learning_rate: float = 0.02
    max_iterations: int = 100
    starts: int = 4
    spread: float = 0.3  # std of the random perturbation of z for starts 2..
    seed: int = 0
    ftol: float = 1e-10
    xtol: float = 1e-10
    gtol: float = 1e-12
    correlation_warning: float = 0.99
    progress: bool = True
    chunk: int = 20  # Adam steps per compiled call (between progress updates)


__all__ = ["INPUT_SAMPLINGS", "FitError", "FitOptions", "Model", "ParamSpec"]
