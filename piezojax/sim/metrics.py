r"""Scalar figures of merit of a run (pure JAX: usable inside losses and under vmap): from a stored
trajectory (``trajectory_metrics``) or accumulated step by step in the scan's carry
(``OnlineMetrics``, the sink of ``sim.run.online_metrics``).

Integrals use the trapezoidal rule on the sample grid. Units: iae mN·s, ise mN²·s, errors mN,
voltages V, rates V/s, times s.

The online metrics (``METRIC_NAMES``) equal ``trajectory_metrics`` of the same run (tested):
``iae`` $\int|e|dt$ [mN·s], ``ise`` $\int e^2dt$ [mN²·s], ``max_abs_e`` [mN],
``max_abs_e_after_1s``, ``barrier_held`` ($|e| < l$ at every sample), ``first_violation_time``
[s] (inf if none), ``max_abs_u`` [V], ``u_min``, ``u_max``, ``max_abs_u_dot`` $\max|v|$ [V/s],
``ise_u_dot`` $\int v^2 dt$ [V²/s] (control effort), ``voltage_excess``
$\int \max(|u| - u_\mathrm{lim}, 0)^2 dt$ [V²·s] (0 without a limit), ``finite``, and
``soft_max_ratio`` $\frac1\beta\log\sum_n e^{\beta |e_n|/l}$ (a smooth upper bound of
$\max|e|/l$, within $\log(N+1)/\beta$; what the attack ascends).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
from jax import Array

if TYPE_CHECKING:
    from piezojax.sim.run import Trajectory

#: Metrics of ``online_metrics``, in CSV order.
METRIC_NAMES = (
    "iae", "ise", "max_abs_e", "max_abs_e_after_1s", "barrier_held", "first_violation_time",
    "max_abs_u", "u_min", "u_max", "max_abs_u_dot", "ise_u_dot", "voltage_excess", "finite",
    "soft_max_ratio",
)  # fmt: skip

#: The signals the online metrics read.
ONLINE_SIGNALS = ("t", "e", "u", "u_dot")
_FLOOR = -1e30  # the smooth maximum's "minus infinity" (finite in float32 too)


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


# --------------------------------------------------------------------------------------------
# Online: accumulated in the scan's carry


def _excess(u: Array, u_limit) -> Array:
    r"""$\max(|u| - u_\mathrm{lim}, 0)$ [V] (0 without a limit)."""
    if u_limit is None:
        return jnp.zeros_like(u)
    return jnp.maximum(jnp.abs(u) - u_limit, 0.0)


@dataclasses.dataclass(frozen=True)
class OnlineMetrics:
    """The sink of ``METRIC_NAMES`` (module docstring) over the ``n_steps + 1`` samples of one
    run: ``start`` its carry, ``record`` one sample, ``result`` the metrics. ``l`` the barrier
    [mN], ``period`` [s] the sample spacing; ``after``, ``beta``, ``cap``, ``soft_after`` and
    ``u_limit`` as ``sim.run.online_metrics`` documents them."""

    n_steps: int
    period: float
    l: Array
    after: float
    beta: float
    cap: float | None
    soft_after: float
    u_limit: Array | float | None

    def start(self, dtype) -> dict:
        zero = jnp.zeros((), dtype)
        return dict(
            sum_ae=zero, sum_e2=zero, max_ae=zero, max_ae_late=jnp.asarray(-jnp.inf, dtype),
            first=jnp.full((), -1, jnp.int32), u_min=jnp.asarray(jnp.inf, dtype),
            u_max=jnp.asarray(-jnp.inf, dtype), max_v=zero, sum_v2=zero, sum_ux=zero,
            lse_m=jnp.asarray(_FLOOR, dtype), lse_s=zero,
        )  # fmt: skip

    def record(self, acc: dict, out: dict, n) -> tuple[dict, None]:
        """``acc`` with sample ``n``'s signals ``out`` (``ONLINE_SIGNALS``) folded in."""
        e, u, v, t = out["e"], out["u"], out["u_dot"], out["t"]
        dtype, l, cap, beta = e.dtype, self.l, self.cap, self.beta
        ae = jnp.abs(e)
        w = jnp.where((n == 0) | (n == self.n_steps), 0.5, 1.0).astype(dtype)
        x = beta * (ae / l if cap is None else jnp.minimum(ae / l, cap))
        # a finite floor, not -inf: exp(-inf - (-inf)) would put NaN into the running sum
        x = jnp.where(t >= self.soft_after - 1e-9, x, _FLOOR) if self.soft_after > 0 else x
        m = jnp.maximum(acc["lse_m"], x)
        return dict(
            sum_ae=acc["sum_ae"] + w * ae,
            sum_e2=acc["sum_e2"] + w * e * e,
            max_ae=jnp.maximum(acc["max_ae"], ae),
            max_ae_late=jnp.where(t >= self.after - 1e-9, jnp.maximum(acc["max_ae_late"], ae),
                                  acc["max_ae_late"]),
            first=jnp.where((acc["first"] < 0) & (ae >= l), n, acc["first"]),
            u_min=jnp.minimum(acc["u_min"], u),
            u_max=jnp.maximum(acc["u_max"], u),
            max_v=jnp.maximum(acc["max_v"], jnp.abs(v)),
            sum_v2=acc["sum_v2"] + w * v * v,
            sum_ux=acc["sum_ux"] + w * _excess(u, self.u_limit) ** 2,
            lse_m=m,
            lse_s=acc["lse_s"] * jnp.exp(acc["lse_m"] - m) + jnp.exp(x - m),
        ), None  # fmt: skip

    def result(self, acc: dict, finite: Array) -> dict[str, Array]:
        """The metrics from the carry after the last sample; ``finite``: the run stayed so."""
        T = jnp.asarray(self.period, acc["sum_ae"].dtype)
        lse = (acc["lse_m"] + jnp.log(acc["lse_s"])) / self.beta
        return dict(
            iae=acc["sum_ae"] * T,
            ise=acc["sum_e2"] * T,
            max_abs_e=acc["max_ae"],
            max_abs_e_after_1s=jnp.where(jnp.isfinite(acc["max_ae_late"]), acc["max_ae_late"],
                                         jnp.nan),
            barrier_held=acc["first"] < 0,
            first_violation_time=jnp.where(acc["first"] < 0, jnp.inf, acc["first"] * T),
            max_abs_u=jnp.maximum(jnp.abs(acc["u_min"]), jnp.abs(acc["u_max"])),
            u_min=acc["u_min"],
            u_max=acc["u_max"],
            max_abs_u_dot=acc["max_v"],
            ise_u_dot=acc["sum_v2"] * T,
            voltage_excess=acc["sum_ux"] * T,
            finite=finite,
            soft_max_ratio=lse,
        )  # fmt: skip
