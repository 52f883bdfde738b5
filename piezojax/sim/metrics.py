"""Scalar figures of merit of a trajectory (pure JAX: usable inside losses and under vmap).

Integrals use the trapezoidal rule on the sample grid. Units: iae mN·s, ise mN²·s, errors mN,
voltages V, rates V/s, times s.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import Array

from piezojax.sim.loop import Trajectory


def _trapezoid_weights(t: Array) -> Array:
    """$w$ with $\\sum_i w_i y_i$ the trapezoidal rule's $\\int y\\,dt$ on the grid ``t``
    (1-D): half the step on either side of each sample."""
    dt = jnp.diff(t)
    zero = jnp.zeros((1,), dt.dtype)
    return 0.5 * (jnp.concatenate([zero, dt]) + jnp.concatenate([dt, zero]))


def _terms(x: dict, l, after: float) -> dict:
    """Each reduced metric as ``(kind, summand)`` over the samples (1-D signals ``x``)."""
    t, e, u = x["t"], x["e"], x["u"]
    w = _trapezoid_weights(t)
    ae = jnp.abs(e)
    late = t >= after - 1e-9
    inf = jnp.full_like(t, jnp.inf)
    out = dict(
        iae=("sum", w * ae),
        ise=("sum", w * (e * e)),
        max_abs_e=("max", ae),
        max_late=("max", jnp.where(late, ae, 0.0)),
        any_late=("max", late.astype(ae.dtype)),
        u_min=("min", u),
        u_max=("max", u),
        first_violation_time=("min", jnp.where(ae >= l, t, inf)),
    )
    if "u_dot" in x:
        out["max_abs_u_dot"] = ("max", jnp.abs(x["u_dot"]))
        out["ise_u_dot"] = ("sum", w * x["u_dot"] ** 2)
    if "u_limit" in x:
        out["voltage_excess"] = ("sum", w * jnp.maximum(jnp.abs(u) - x["u_limit"], 0.0) ** 2)
    if "delta_hat" in x:
        out["peak_delta_hat"] = ("max", jnp.abs(x["delta_hat"]))
    return out


_REDUCE = dict(sum=(jnp.sum, jnp.add, 0.0), max=(jnp.max, jnp.maximum, -jnp.inf),
               min=(jnp.min, jnp.minimum, jnp.inf))  # fmt: skip


def _reduce_plain(x: dict, l, after: float) -> dict:
    return {k: _REDUCE[kind][0](y) for k, (kind, y) in _terms(x, l, after).items()}


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def _reduce_fused(x: dict, l, after: float) -> dict:
    """``_reduce_plain`` in one pass over the samples: one variadic ``lax.reduce`` instead of a
    loop per metric (XLA:CPU has no multi-output fusion). Differentiated as ``_reduce_plain``."""
    terms = _terms(x, l, after)
    kinds = [kind for kind, _ in terms.values()]
    ops = tuple(y for _, y in terms.values())
    init = tuple(jnp.asarray(_REDUCE[k][2], y.dtype) for k, y in zip(kinds, ops, strict=True))

    def combine(a, b):
        return tuple(_REDUCE[k][1](p, q) for k, p, q in zip(kinds, a, b, strict=True))

    return dict(zip(terms, jax.lax.reduce(ops, init, combine, (0,)), strict=True))


@_reduce_fused.defjvp
def _reduce_fused_jvp(after, primals, tangents):
    return jax.jvp(lambda x, l: _reduce_plain(x, l, after), primals, tangents)


def trajectory_metrics(
    traj: Trajectory, l: Array, after: float = 1.0, u_limit: float | None = None
) -> dict[str, Array]:
    """``iae`` $\\int|e|dt$, ``ise`` $\\int e^2 dt$, ``max_abs_e``, ``max_abs_e_after_1s`` (after
    ``after`` s), ``u_min``, ``u_max``, ``max_abs_u_dot``, ``ise_u_dot`` $\\int v^2 dt$ [V²/s]
    and ``voltage_excess`` $\\int \\max(|u| - u_\\mathrm{lim}, 0)^2 dt$ [V²·s] (0 without
    ``u_limit``), ``peak_delta_hat``, ``barrier_held``
    ($|e| < l$ at every sample), ``first_violation_time`` (first t with $|e| \\ge l$, inf if none),
    ``finite`` (the simulation never went non-finite).

    Signals of one trajectory (1-D; ``vmap`` for a batch), reduced in one pass over the samples.
    """
    x = {k: traj[k] for k in ("t", "e", "u", "u_dot", "delta_hat") if k in traj.signals}
    if jnp.ndim(x["e"]) != 1:
        raise ValueError(
            f"trajectory_metrics takes one trajectory (1-D signals), got e of shape "
            f"{jnp.shape(x['e'])}; use jax.vmap(trajectory_metrics, (0, None)) for a batch"
        )
    if u_limit is not None:
        x["u_limit"] = jnp.asarray(u_limit, x["u"].dtype)
    r = _reduce_fused(x, l, after)
    zero = jnp.zeros_like(r["iae"])
    first = r["first_violation_time"]
    out = dict(
        iae=r["iae"],
        ise=r["ise"],
        max_abs_e=r["max_abs_e"],
        # NaN (JSON null) when the run ends before ``after``: no data is not perfect tracking
        max_abs_e_after_1s=jnp.where(r["any_late"] > 0, r["max_late"], jnp.nan),
        u_min=r["u_min"],
        u_max=r["u_max"],
        barrier_held=~(first < jnp.inf),
        first_violation_time=first,
        finite=traj.nonfinite_step < 0,
    )
    if "u_dot" in x:
        out["max_abs_u_dot"] = r["max_abs_u_dot"]
        out["ise_u_dot"] = r["ise_u_dot"]
    out["voltage_excess"] = r.get("voltage_excess", zero)
    if "delta_hat" in x:
        out["peak_delta_hat"] = r["peak_delta_hat"]
    return out
