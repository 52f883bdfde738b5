r"""The tuning objective: per-scenario metrics under a gain vector, the cost $J$ of a scenario,
its aggregate over a batch, and the set statistics that normalise and report it.

**Objective** per scenario (``Objective``), from ``sim.run.online_metrics``:

$$ J = w_e\,\frac{\mathrm{ISE}}{\mathrm{ISE}_0} + w_v\,\frac{\int v^2 dt}{E_0}
   + w_u\,\frac1T\!\int\!\Big(\frac{\max(|u| - u_\mathrm{lim}, 0)}{u_\mathrm{lim}}\Big)^2 dt
   + w_b\,\psi(r), $$

$\mathrm{ISE}_0$, $E_0$ the training-set means under the initial gains (so each term is 1 at the
start), $r$ the smooth maximum of $|e|/l$ (``soft_max_ratio``, capped at 1.5) and
$\psi(r) = -\log(1 - s^2)$, $s = (r - r_\mathrm{on})/(1 - r_\mathrm{on})$ for $r > r_\mathrm{on}$
(0 below; continued linearly past $s = 0.95$ so that a broken barrier keeps a finite gradient):
a penalty that grows without bound as $\max|e|$ approaches $l$. Aggregated over the batch as
the mean or as $\mathrm{CVaR}_\alpha$ (the mean of the worst $\lceil \alpha n \rceil$).

Units: ISE mN²·s, effort $\int v^2 dt$ V²/s.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING

import jax.numpy as jnp
import numpy as np
from jax import Array

from piezojax._pytree import replace
from piezojax.gradients.strategy import Strategy
from piezojax.sim.loop import LoopParams
from piezojax.sim.run import AUTO, online_metrics
from piezojax.sim.settings import SimSettings
from piezojax.studies.scenarios import Draw

if TYPE_CHECKING:
    from piezojax.studies.tune import TuneSpec

#: Reported per-scenario metrics (``online_metrics`` names).
REPORTED = ("ise", "iae", "max_abs_e", "ise_u_dot", "max_abs_u", "max_abs_u_dot",
            "voltage_excess", "barrier_held", "finite")  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Objective:
    """Weights of the per-scenario objective (module docstring): ``ise``, ``effort``,
    ``voltage`` (with ``u_limit`` [V]), ``barrier`` (with ``barrier_on``, the $r$ where it
    starts), ``beta`` of the smooth maximum, ``sign_eps`` [mN] smoothing of the sliding-mode
    sign in the training objective (0: exact)."""

    ise: float = 1.0
    effort: float = 0.1
    voltage: float = 100.0
    u_limit: float = 150.0
    barrier: float = 0.1
    barrier_on: float = 0.9
    beta: float = 300.0
    sign_eps: float = 0.01

    def __post_init__(self):
        for n in ("ise", "effort", "voltage", "barrier", "sign_eps"):
            v = getattr(self, n)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"objective.{n} must be a number >= 0, got {v!r}")
        for n in ("u_limit", "beta"):
            v = getattr(self, n)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"objective.{n} must be a number > 0, got {v!r}")
        if not 0.0 <= self.barrier_on < 1.0:
            raise ValueError(f"objective.barrier_on must be in [0, 1), got {self.barrier_on!r}")


# --------------------------------------------------------------------------------------------
# Per-scenario metrics and cost


def barrier_penalty(r: Array, r_on: float, s_lin: float = 0.95) -> Array:
    """$\\psi(r)$ of the module docstring: 0 for $r \\le r_\\mathrm{on}$, $-\\log(1 - s^2)$
    above, linear (C¹) past $s$ = ``s_lin``."""
    s = jnp.maximum((r - r_on) / (1.0 - r_on), 0.0)
    sc = jnp.minimum(s, s_lin)
    inner = -jnp.log1p(-(sc**2))
    slope = 2.0 * s_lin / (1.0 - s_lin**2)
    return inner + slope * jnp.maximum(s - s_lin, 0.0)


def scenario_metrics(params: LoopParams, d: Draw, settings: SimSettings, obj: Objective,
                     checkpoint: bool = False, gradient: Strategy = AUTO) -> dict[str, Array]:  # fmt: skip
    """``online_metrics`` of one drawn scenario under ``params``' gains (the drawn plant kept)."""
    p = replace(d.params, observer=params.observer, controller=params.controller)
    return online_metrics(p, d.scenario, settings, d.noise_std, d.noise_key, beta=obj.beta,
                          cap=1.5, checkpoint=checkpoint, delay=d.delay,
                          u_limit=obj.u_limit, gradient=gradient)  # fmt: skip


def scenario_cost(m: dict, obj: Objective, norm: dict, t_end: float) -> Array:
    """$J$ of one scenario from its metrics; ``norm`` holds ``ise0`` and ``effort0``."""
    volt = m["voltage_excess"] / (obj.u_limit**2 * t_end)
    return (
        obj.ise * m["ise"] / norm["ise0"]
        + obj.effort * m["ise_u_dot"] / norm["effort0"]
        + obj.voltage * volt
        + obj.barrier * barrier_penalty(m["soft_max_ratio"], obj.barrier_on)
    )


def aggregate_weights(cost: Array, ok: Array, spec: TuneSpec) -> Array:
    """Weights $w_i$ with $\\sum_i w_i J_i$ = the aggregate over the finite scenarios ``ok``:
    $1/n_\\mathrm{ok}$ (mean) or $1/k$ on the $k = \\lceil\\alpha n_\\mathrm{ok}\\rceil$ largest
    (CVaR). Zero where not ``ok``."""
    n_ok = jnp.maximum(jnp.sum(ok), 1)
    if spec.aggregate == "mean":
        return jnp.where(ok, 1.0 / n_ok, 0.0).astype(cost.dtype)
    k = jnp.maximum(jnp.ceil(spec.cvar_alpha * n_ok), 1)
    c = jnp.where(ok, cost, -jnp.inf)
    rank = jnp.argsort(jnp.argsort(-c))  # 0 = worst
    return jnp.where(ok & (rank < k), 1.0 / k, 0.0).astype(cost.dtype)


def training_params(params: LoopParams, obj: Objective) -> LoopParams:
    """The training objective's law: the sliding-mode sign smoothed by ``sign_eps``."""
    if params.controller.kind != "smc_ff":
        return params
    eps = jnp.asarray(obj.sign_eps, params.controller.sign_eps.dtype)
    return replace(params, controller=replace(params.controller, sign_eps=eps))


def normalisers(m: dict) -> dict[str, float]:
    """``ise0`` and ``effort0``: the mean ISE and $\\int v^2 dt$ of finite scenarios."""
    ok = np.asarray(m["finite"]).astype(bool)
    if not ok.any():
        raise ValueError("every training scenario diverges with the initial gains")
    return dict(ise0=float(np.mean(m["ise"][ok])), effort0=float(np.mean(m["ise_u_dot"][ok])))


def summary(m: dict) -> dict[str, float]:
    """Means and extremes of evaluated metrics over a set (finite scenarios for the means)."""
    ok = np.asarray(m["finite"]).astype(bool)
    mean = lambda k: float(np.mean(m[k][ok])) if ok.any() else math.nan  # noqa: E731
    return dict(
        mean_ise=mean("ise"), mean_iae=mean("iae"), mean_effort=mean("ise_u_dot"),
        mean_max_abs_e=mean("max_abs_e"), max_abs_e=float(np.max(m["max_abs_e"])),
        max_abs_u=float(np.max(m["max_abs_u"])), max_abs_u_dot=float(np.max(m["max_abs_u_dot"])),
        barrier_held=int(np.sum(m["barrier_held"] & ok)), n=int(ok.size), nonfinite=int((~ok).sum()),
    )  # fmt: skip
