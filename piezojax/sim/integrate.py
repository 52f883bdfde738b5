r"""Fixed-step explicit Runge–Kutta integration (RK4, Dormand–Prince 5 = Simulink ode5).

One function, ``rk_step``, advances $x' = F(x, w_i)$ over one step $\Delta t$ given the inputs
$w_i$ already evaluated at the stage times $t + c_i \Delta t$ (signals are hoisted out of the
step, docs/design.md). Used by the closed loop and by the identification models alike.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from piezojax.sim.hooks import NO_HOOKS, Hooks


@dataclasses.dataclass(frozen=True)
class Tableau:
    """An explicit Butcher tableau: ``a`` lower-triangular rows, weights ``b``, nodes ``c``."""

    name: str
    a: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    c: tuple[float, ...]
    order: int

    @property
    def stages(self) -> int:
        return len(self.b)

    def stage_times(self, t0, dt):
        """Stage times $t_0 + c_i \\Delta t$, shape ``t0.shape + (stages,)`` (NumPy, float64)."""
        return np.asarray(t0, dtype=float)[..., None] + np.asarray(self.c) * dt


RK4 = Tableau(
    "rk4",
    a=((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)),
    b=(1 / 6, 1 / 3, 1 / 3, 1 / 6),
    c=(0.0, 0.5, 0.5, 1.0),
    order=4,
)

#: Dormand–Prince 5(4), the 5th-order solution only (6 stages), as Simulink's fixed-step ode5.
DOPRI5 = Tableau(
    "dopri5",
    a=(
        (),
        (1 / 5,),
        (3 / 40, 9 / 40),
        (44 / 45, -56 / 15, 32 / 9),
        (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
        (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
    ),
    b=(35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84),
    c=(0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0),
    order=5,
)

EULER = Tableau("euler", a=((),), b=(1.0,), c=(0.0,), order=1)

TABLEAUX = {t.name: t for t in (RK4, DOPRI5, EULER)}


def tableau(name: str) -> Tableau:
    if name not in TABLEAUX:
        raise ValueError(f"integration method must be one of {sorted(TABLEAUX)}, got {name!r}")
    return TABLEAUX[name]


def _axpy(x, dt, coeffs, ks):
    """$x + \\Delta t \\sum_j a_j k_j$ over pytrees, skipping zero coefficients."""
    terms = [(a, k) for a, k in zip(coeffs, ks, strict=True) if a != 0.0]
    if not terms:
        return x

    def comb(xl, *kl):
        acc = terms[0][0] * kl[0]
        for (a, _), k in zip(terms[1:], kl[1:], strict=True):
            acc = acc + a * k
        return xl + dt * acc

    return jax.tree.map(comb, x, *[k for _, k in terms])


def rk_step(
    vector_field: Callable[[Any, Any], tuple[Any, Any]],
    x: Any,
    dt: float,
    stage_inputs: Any,
    tab: Tableau,
    hooks: Hooks = NO_HOOKS,
) -> tuple[Any, Any]:
    """One explicit RK step of $x' = F(x, w)$.

    ``vector_field(x, w) -> (dx, aux)``; ``stage_inputs`` is a pytree whose leaves have a leading
    axis of length ``tab.stages`` (the inputs at each stage time). Returns the new state and the
    ``aux`` of the first stage, i.e. the signals at the start of the step (what a Simulink
    "major step" logs). ``hooks`` (``sim.hooks``, bound to the step): each stage's state passes
    ``hooks.stage_state`` before ``vector_field`` reads it, each derivative ``hooks.stage_rate``.
    """
    ks = []
    aux0 = None
    for i in range(tab.stages):
        xi = hooks.stage_state(_axpy(x, dt, tab.a[i], ks))
        wi = jax.tree.map(lambda w, i=i: w[i], stage_inputs)
        k, aux = vector_field(xi, wi)
        k = hooks.stage_rate(k)
        if i == 0:
            aux0 = aux
        ks.append(k)
    return _axpy(x, dt, tab.b, ks), aux0
