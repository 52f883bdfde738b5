r"""Online metrics: one closed-loop run whose figures of merit are accumulated in the scan's carry
instead of stored trajectories.

``online_metrics(params, scenario, settings, noise_std, noise_key)`` keeps memory $O(1)$ in the
horizon (only a block of ``block`` steps of hoisted signals lives at a time: an outer scan over
blocks, an inner scan over steps). The metrics equal ``metrics.trajectory_metrics`` of
``simulate`` on the same run (tested): ``iae`` $\int|e|dt$ [mN·s], ``ise`` $\int e^2dt$ [mN²·s]
(trapezoidal on the sample grid), ``max_abs_e`` [mN], ``max_abs_e_after_1s``, ``barrier_held``
($|e| < l$ at every sample), ``first_violation_time`` [s] (inf if none), ``max_abs_u`` [V],
``u_min``, ``u_max``, ``max_abs_u_dot`` $\max|v|$ [V/s], ``ise_u_dot`` $\int v^2 dt$ [V²/s]
(control effort), ``voltage_excess`` $\int \max(|u| - u_\mathrm{lim}, 0)^2 dt$ [V²·s] (0 without
a limit), ``finite``, and ``soft_max_ratio`` $\frac1\beta\log\sum_n e^{\beta |e_n|/l}$ (a
smooth upper bound of $\max|e|/l$, within $\log(N+1)/\beta$; what the attack ascends).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from piezojax import limits
from piezojax.models.signals import measurement_noise
from piezojax.sim.loop import (
    LoopParams,
    Scenario,
    SimSettings,
    init,
    pack_model,
    stage_inputs,
    step,
    with_sensitivities,
)

#: Metrics of ``online_metrics``, in CSV order.
METRIC_NAMES = (
    "iae", "ise", "max_abs_e", "max_abs_e_after_1s", "barrier_held", "first_violation_time",
    "max_abs_u", "u_min", "u_max", "max_abs_u_dot", "ise_u_dot", "voltage_excess", "finite",
    "soft_max_ratio",
)  # fmt: skip


_SAVE = ("t", "e", "u", "u_dot")
_FLOOR = -1e30  # the smooth maximum's "minus infinity" (finite in float32 too)


def block_length(n_steps: int, target: int = 100) -> int:
    """The largest divisor of ``n_steps`` not above ``target`` (steps per hoisted block)."""
    for b in range(min(target, n_steps), 0, -1):
        if n_steps % b == 0:
            return b
    return 1


# --------------------------------------------------------------------------------------------
# One run, metrics online


def _excess(u: Array, u_limit) -> Array:
    r"""$\max(|u| - u_\mathrm{lim}, 0)$ [V] (0 without a limit)."""
    if u_limit is None:
        return jnp.zeros_like(u)
    return jnp.maximum(jnp.abs(u) - u_limit, 0.0)


def online_metrics(
    params: LoopParams,
    scenario: Scenario,
    settings: SimSettings,
    noise_std: Array | float = 0.0,
    noise_key: Array | None = None,
    *,
    after: float = 1.0,
    beta: float = 50.0,
    block: int | None = None,
    checkpoint: bool = False,
    cap: float | None = None,
    soft_after: float = 0.0,
    delay: Array | int | None = None,
    u_limit: float | Array | None = None,
) -> dict[str, Array]:
    """Simulate like ``simulate`` and return the metrics (module docstring) without storing the
    trajectory. ``noise_key=None`` (or ``noise_std = 0`` with ``noise_key=None``) means no
    measurement noise; otherwise sample n gets ``measurement_noise(noise_key, noise_std, n)``.
    ``block``: steps per hoisted block (default: the largest divisor of ``n_steps`` ≤ 100).
    ``checkpoint``: ``jax.checkpoint`` each block (memory $O(\\sqrt N)$ for reverse-mode
    gradients through long horizons). ``cap``: the smooth maximum uses $\\min(|e|/l,$ ``cap``$)$
    (a bounded objective once the barrier is broken) over the samples with $t \\ge$
    ``soft_after`` [s] (to look past the initial transient). ``delay``: the sensor delay in
    sample periods (``closed_loop.step``; needs ``settings.max_delay`` >= it, clipped to it under
    tracing; ``None`` = 0). ``u_limit`` [V]: the voltage limit of ``voltage_excess`` (``None``:
    no limit, 0). Differentiable (by forward sensitivities for as few scalars as ``simulate``,
    ``settings.sensitivity_limits``, the reverse pass by default in the sampled mode; the
    Jacobian it keeps is metrics x scalars); jit it with ``settings`` static."""
    s = settings.replace(save=_SAVE)
    N = s.n_steps
    limits.check_int32(N + 1, f"'simulation.t_end' = {s.t_end:g} s ({N:.3g} steps of "
                       f"{s.period:g} s)", "use a shorter t_end or a larger dt")  # fmt: skip
    B = block_length(N) if block is None else block
    if N % B:
        raise ValueError(f"block = {B} must divide n_steps = {N}")
    if delay is not None:
        delay = jnp.asarray(delay, jnp.int32)
    kw = dict(after=after, beta=beta, block=B, checkpoint=checkpoint, cap=cap,
              soft_after=soft_after)  # fmt: skip
    run = with_sensitivities(_online_metrics, s, **kw)
    return run(params, scenario, noise_std, noise_key, delay, u_limit)


def _online_metrics(params, scenario, noise_std, noise_key, delay, u_limit, *, settings, after,
                    beta, block, checkpoint, cap, soft_after,
                    live=None) -> dict[str, Array]:  # fmt: skip
    """``online_metrics`` with its arguments checked and ``block`` chosen."""
    dtype = jnp.result_type(params.plant.A, scenario.f0)
    s, B = settings, block
    N = s.n_steps
    packed, unpack = pack_model(params, live)
    l = params.controller.l
    T = jnp.asarray(s.period, dtype)

    def noise_at(n):
        if noise_key is None:
            return jnp.zeros((), dtype)
        return measurement_noise(noise_key, noise_std, n, dtype)

    zero = jnp.zeros((), dtype)
    acc0 = dict(
        sum_ae=zero, sum_e2=zero, max_ae=zero, max_ae_late=jnp.asarray(-jnp.inf, dtype),
        first=jnp.full((), -1, jnp.int32), u_min=jnp.asarray(jnp.inf, dtype),
        u_max=jnp.asarray(-jnp.inf, dtype), max_v=zero, sum_v2=zero, sum_ux=zero,
        lse_m=jnp.asarray(_FLOOR, dtype), lse_s=zero,
    )  # fmt: skip

    def accumulate(acc, out, n):
        e, u, v, t = out["e"], out["u"], out["u_dot"], out["t"]
        ae = jnp.abs(e)
        w = jnp.where((n == 0) | (n == N), 0.5, 1.0).astype(dtype)
        x = beta * (ae / l if cap is None else jnp.minimum(ae / l, cap))
        # a finite floor, not -inf: exp(-inf - (-inf)) would put NaN into the running sum
        x = jnp.where(t >= soft_after - 1e-9, x, _FLOOR) if soft_after > 0 else x
        m = jnp.maximum(acc["lse_m"], x)
        return dict(
            sum_ae=acc["sum_ae"] + w * ae,
            sum_e2=acc["sum_e2"] + w * e * e,
            max_ae=jnp.maximum(acc["max_ae"], ae),
            max_ae_late=jnp.where(t >= after - 1e-9, jnp.maximum(acc["max_ae_late"], ae),
                                  acc["max_ae_late"]),
            first=jnp.where((acc["first"] < 0) & (ae >= l), n, acc["first"]),
            u_min=jnp.minimum(acc["u_min"], u),
            u_max=jnp.maximum(acc["u_max"], u),
            max_v=jnp.maximum(acc["max_v"], jnp.abs(v)),
            sum_v2=acc["sum_v2"] + w * v * v,
            sum_ux=acc["sum_ux"] + w * _excess(u, u_limit) ** 2,
            lse_m=m,
            lse_s=acc["lse_s"] * jnp.exp(acc["lse_m"] - m) + jnp.exp(x - m),
        )  # fmt: skip

    def one_step(state, x):
        carry, acc = state
        n, w, nz = x
        inp = dict(w, noise=nz)
        if s.max_delay > 0:
            inp["delay"] = jnp.zeros((), jnp.int32) if delay is None else delay
        carry, out = step(unpack(packed), carry, inp, s)
        return (carry, accumulate(acc, out, n)), None

    def one_block(state, b):
        # signals and noise of the whole block at once (vectorised), then the steps
        ns = b * B + jnp.arange(B, dtype=jnp.int32)
        grid = stage_inputs(scenario, ns, s, dtype)
        state, _ = jax.lax.scan(one_step, state, (ns, grid, jax.vmap(noise_at)(ns)))
        return state, None

    if checkpoint:
        one_block = jax.checkpoint(one_block)
    state = (init(params, scenario, s), acc0)
    state, _ = jax.lax.scan(one_block, state, jnp.arange(N // B, dtype=jnp.int32))
    # the last sample (t = t_end), from the final state, as simulate does
    n_last = jnp.asarray(N, jnp.int32)
    last = (n_last, stage_inputs(scenario, n_last, s, dtype), noise_at(n_last))
    (carry, acc), _ = one_step(state, last)
    lse = (acc["lse_m"] + jnp.log(acc["lse_s"])) / beta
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
        finite=carry.nonfinite_step < 0,
        soft_max_ratio=lse,
    )  # fmt: skip
