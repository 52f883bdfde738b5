"""Scalar figures of merit of a trajectory (pure JAX: usable inside losses and under vmap).

Integrals use the trapezoidal rule on the sample grid. Units: iae mN·s, ise mN²·s, errors mN,
voltages V, rates V/s, times s.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from .closed_loop import Trajectory


def trapezoid(y: Array, t: Array) -> Array:
    """$\\int y\\,dt$ by the trapezoidal rule along the last axis."""
    return jnp.sum(0.5 * (y[..., 1:] + y[..., :-1]) * jnp.diff(t, axis=-1), axis=-1)


def trajectory_metrics(
    traj: Trajectory, l: Array, after: float = 1.0, u_limit: float | None = None
) -> dict[str, Array]:
    """``iae`` $\\int|e|dt$, ``ise`` $\\int e^2 dt$, ``max_abs_e``, ``max_abs_e_after_1s`` (after
    ``after`` s), ``u_min``, ``u_max``, ``max_abs_u_dot``, ``ise_u_dot`` $\\int v^2 dt$ [V²/s]
    and ``voltage_excess`` $\\int \\max(|u| - u_\\mathrm{lim}, 0)^2 dt$ [V²·s] (0 without
    ``u_limit``), ``peak_delta_hat``, ``barrier_held``
    ($|e| < l$ at every sample), ``first_violation_time`` (first t with $|e| \\ge l$, inf if none),
    ``finite`` (the simulation never went non-finite)."""
    t, e, u = traj["t"], traj["e"], traj["u"]
    ae = jnp.abs(e)
    late = t >= after - 1e-9
    violated = ae >= l
    first = jnp.where(jnp.any(violated), t[jnp.argmax(violated)], jnp.inf)
    out = dict(
        iae=trapezoid(ae, t),
        ise=trapezoid(e * e, t),
        max_abs_e=jnp.max(ae),
        # NaN (JSON null) when the run ends before ``after``: no data is not perfect tracking
        max_abs_e_after_1s=jnp.where(jnp.any(late), jnp.max(jnp.where(late, ae, 0.0)), jnp.nan),
        u_min=jnp.min(u),
        u_max=jnp.max(u),
        barrier_held=~jnp.any(violated),
        first_violation_time=first,
        finite=traj.nonfinite_step < 0,
    )
    if "u_dot" in traj.signals:
        out["max_abs_u_dot"] = jnp.max(jnp.abs(traj["u_dot"]))
        out["ise_u_dot"] = trapezoid(traj["u_dot"] ** 2, t)
    excess = jnp.zeros_like(u) if u_limit is None else jnp.maximum(jnp.abs(u) - u_limit, 0.0)
    out["voltage_excess"] = trapezoid(excess**2, t)
    if "delta_hat" in traj.signals:
        out["peak_delta_hat"] = jnp.max(jnp.abs(traj["delta_hat"]))
    return out
