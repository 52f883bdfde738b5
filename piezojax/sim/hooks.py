"""Named points of the integrator and the loop where a value may pass through a transformation
that keeps it: the identity here.

The step of the closed loop (``sim.loop``) and the Runge-Kutta integrator (``sim.integrate``)
call ``hooks.at(n)`` once per step (``n``: the step counter) and then, on the object it
returns, ``stage_state`` on each stage's state before the vector field reads it,
``stage_rate`` on each stage's derivative, and ``control`` on the control law's output. The
physics never depends on them: a backend or a gradient strategy supplies hooks that steer the
compiler without changing a value or a derivative (the scan driver passes
``piezojax._xla.barrier.FusionBarriers``, XLA:CPU's fusion barriers); a user's own scan of
``step`` gets these identities.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Hooks:
    """Every hook the identity (static: hashable, no arrays)."""

    def at(self, n) -> Hooks:
        """The hooks of the step with counter ``n``."""
        return self

    def stage_state(self, x):
        return x

    def stage_rate(self, k):
        return k

    def control(self, v):
        return v


#: The identity hooks (the default of ``step`` and ``rk_step``).
NO_HOOKS = Hooks()

__all__ = ["NO_HOOKS", "Hooks"]
