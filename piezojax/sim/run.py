r"""The one scan driver of the closed loop, with two output sinks: the trajectory (``simulate``) or
metrics accumulated in the scan's carry (``online_metrics``).

``drive`` scans ``sim.loop.step`` over the sample grid and hands each step's signals to a sink:
the trajectory sink stacks them (``Trajectory``: ``n_steps + 1`` samples), the metrics sink
folds them into running sums and maxima (``sim.metrics.OnlineMetrics``), so that memory stays
$O(1)$ in the horizon (only a block of ``block`` steps of hoisted signals lives at a time: an
outer scan over blocks, an inner scan over steps). Both end with the last sample
($t = t_\text{end}$), evaluated from the final state as the step's outputs.

How a gradient is computed is the ``gradient`` argument (``piezojax.gradients``): the driver
resolves it once per call (``gradients.strategy.resolve``) into a plan, and applies it here,
outside the physics: the step's hooks become XLA:CPU's fusion barriers
(``piezojax._xla.barrier.FusionBarriers``), the step is rematerialised or not, blocks of steps
are checkpointed or not, the perturbed constants are packed (``gradients.packing``), and
forward sensitivities replace the reverse pass within the plan's limits.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from piezojax import limits
from piezojax._pytree import pytree_dataclass
from piezojax._xla import cache as compile_cache
from piezojax._xla.barrier import FusionBarriers
from piezojax._xla.internals import is_tracer
from piezojax.gradients.checkpoint import checkpointed_scan, rematerialize
from piezojax.gradients.packing import pack_model
from piezojax.gradients.strategy import Auto, Plan, Strategy, resolve, with_sensitivities
from piezojax.models.signals import measurement_noise
from piezojax.sim.diagnostics import check_finite, check_simulation_size
from piezojax.sim.loop import (
    LoopParams,
    Scenario,
    init,
    prepare,
    stage_inputs,
    stage_tables,
    step,
)
from piezojax.sim.metrics import ONLINE_SIGNALS, OnlineMetrics
from piezojax.sim.settings import SimSettings

#: The defaults of ``simulate``: the nominal settings, and the ``Auto()`` gradient strategy.
DEFAULT_SETTINGS = SimSettings()
AUTO = Auto()


@pytree_dataclass
class Trajectory:
    """Signals on the sample grid (``n_steps + 1`` samples) and the divergence record."""

    signals: dict
    nonfinite_step: Array

    def __getitem__(self, name: str) -> Array:
        return self.signals[name]


def block_length(n_steps: int, target: int = 100) -> int:
    """The largest divisor of ``n_steps`` not above ``target`` (steps per hoisted block)."""
    for b in range(min(target, n_steps), 0, -1):
        if n_steps % b == 0:
            return b
    return 1


# --------------------------------------------------------------------------------------------
# The driver


def step_function(settings: SimSettings, plan: Plan):
    """``step`` for ``settings`` as ``plan`` runs it: with the fusion barriers as its hooks, and
    under ``jax.checkpoint`` where the plan rematerialises it."""
    run = functools.partial(
        step, settings=settings, hooks=FusionBarriers(settings.mode, plan.remat)
    )
    return rematerialize(run, settings.mode) if plan.remat else run


def drive(params: LoopParams, scenario: Scenario, settings: SimSettings, plan: Plan, *, dtype,
          acc0, record, noise, delay=None, live=None, block: int | None = None,
          checkpoint: bool = False):  # fmt: skip
    """Scan the loop over its ``n_steps`` steps and the last sample; the sink is ``acc0`` (its
    carry) and ``record(acc, out, n) -> (acc, y)`` (fold step ``n``'s signals ``out`` into the
    carry, emit ``y``, stacked by the scan).

    ``noise``: the measurement noise [mN], an array of every sample's (``n_steps + 1``) or a
    function of one sample's index. ``delay``: the sensor delay (int32 scalar or ``None`` = 0).
    ``live``: the perturbed inputs (``gradients.packing.pack_model``). ``block = None``: every
    step's inputs at once (hoisted on the whole grid where ``settings.hoist``, else evaluated in
    the step) and one scan, over checkpointed blocks of about $\\sqrt N$ steps with
    ``checkpoint``; ``block = B`` (dividing ``n_steps``): an outer scan over blocks of B steps
    that evaluates each block's inputs, each block ``jax.checkpoint``-ed with ``checkpoint``.

    Returns ``(end, past, acc, ys, y_last)``: the carry at $t_\\text{end}$, the carry after the
    last sample's step, the sink's carry after the last sample, the outputs of steps 0 … N-1
    and those of the last sample.
    """
    packed, unpack = pack_model(prepare, params, live)
    run_step = step_function(settings, plan)
    N = settings.n_steps

    def noise_of(ns):
        if callable(noise):
            return jax.vmap(noise)(ns) if jnp.ndim(ns) else noise(ns)
        return noise[ns]

    def one_step(state, x):
        carry, acc = state
        n, w, nz = x
        w = stage_inputs(scenario, n, settings, dtype) if w is None else w
        inp = dict(w, noise=nz)
        if settings.max_delay > 0:
            inp["delay"] = jnp.zeros((), jnp.int32) if delay is None else delay
        carry, out = run_step(unpack(packed), carry, inp)
        acc, y = record(acc, out, n)
        return (carry, acc), y

    state = (init(params, scenario, settings), acc0)
    if block is None:
        steps = jnp.arange(N + 1, dtype=jnp.int32)
        grid = stage_inputs(scenario, steps, settings, dtype) if settings.hoist else None
        xs = (steps, grid, noise_of(steps) if callable(noise) else noise)
        head = jax.tree.map(lambda a: a[:N], xs)
        tail = jax.tree.map(lambda a: a[N], xs)
        if checkpoint:
            state, ys = checkpointed_scan(one_step, state, head, N)
        else:
            state, ys = jax.lax.scan(one_step, state, head)
    else:
        # what the blocks' signals need of the scenario alone, once (e.g. phasor tables)
        tables = stage_tables(scenario, block, settings, dtype)

        def one_block(state, b):
            # signals and noise of the whole block at once (vectorised), then the steps
            ns = b * block + jnp.arange(block, dtype=jnp.int32)
            xs = (ns, stage_inputs(scenario, ns, settings, dtype, tables), noise_of(ns))
            return jax.lax.scan(one_step, state, xs)

        if checkpoint:
            one_block = jax.checkpoint(one_block)
        state, ys = jax.lax.scan(one_block, state, jnp.arange(N // block, dtype=jnp.int32))
        ys = jax.tree.map(lambda a: a.reshape((N,) + a.shape[2:]), ys)
        n_last = jnp.asarray(N, jnp.int32)
        tail = (n_last, stage_inputs(scenario, n_last, settings, dtype), noise_of(n_last))
    end = state[0]
    (past, acc), y_last = one_step(state, tail)
    return end, past, acc, ys, y_last


# --------------------------------------------------------------------------------------------
# Trajectory sink


def _run(params: LoopParams, scenario: Scenario, noise, delay, *, settings: SimSettings,
         plan: Plan, live=None) -> Trajectory:  # fmt: skip
    dtype = jnp.result_type(params.plant.p, scenario.f0)
    N = settings.n_steps
    noise = jnp.zeros(N + 1, dtype) if noise is None else jnp.asarray(noise, dtype)
    end, _, _, ys, last = drive(params, scenario, settings, plan, dtype=dtype, acc0=(),
                                record=lambda acc, out, n: (acc, out), noise=noise, delay=delay,
                                live=live, checkpoint=plan.checkpoint)  # fmt: skip
    signals = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), ys, last)
    return Trajectory(signals=signals, nonfinite_step=end.nonfinite_step)


_run_compiled = jax.jit(_run, static_argnames=("settings", "plan"))


def simulate(
    params: LoopParams,
    scenario: Scenario,
    settings: SimSettings = DEFAULT_SETTINGS,
    noise: Array | None = None,
    check: bool = True,
    delay: int | Array | None = None,
    *,
    gradient: Strategy = AUTO,
) -> Trajectory:
    """Simulate the closed loop on $t \\in [0, t_\\text{end}]$; samples every ``settings.period``.

    ``noise``: optional measurement noise [mN], shape ``(n_steps + 1,)``, held over each step.
    Pure and jitted; ``vmap`` and ``grad`` through it freely. With ``check=True`` and concrete
    (untraced) results, a divergence raises ``SimulationDiverged`` saying when and what; under
    a transformation (or with ``check=False``) read ``traj.nonfinite_step`` (-1 = finite).
    ``delay``: the sensor delay in sample periods (``step``), an integer
    0 ≤ delay ≤ ``settings.max_delay`` (``None`` = 0); may be traced (``vmap`` over delays).
    ``gradient``: how a derivative through it is computed (``piezojax.gradients``: ``Auto()``,
    ``Reverse(...)``, ``ForwardSensitivity(...)``; the same derivatives, to rounding).
    A trajectory that would not fit in memory is refused before it is allocated
    (``check_simulation_size``: ``limits.TooLarge``, a ``ValueError`` naming ``t_end``).
    """
    if delay is not None and not is_tracer(delay):
        d = np.asarray(delay)
        if (
            d.ndim
            or not np.issubdtype(d.dtype, np.integer)
            or not 0 <= int(d) <= settings.max_delay
        ):
            raise ValueError(
                f"delay must be an integer in [0, settings.max_delay = {settings.max_delay}], "
                f"got {delay!r} (raise SimSettings.max_delay for longer delays)"
            )
    if delay is not None:
        delay = jnp.asarray(delay, jnp.int32)
    plan = resolve(gradient, settings)
    # refuse, before anything is allocated, a trajectory that cannot fit (a vmap around this
    # call is not seen: the check is for one run, which a batch needs at least)
    check_simulation_size(settings, jnp.dtype(jnp.result_type(params.plant.p)).itemsize)
    # The compiled loop inside the custom JVP of with_sensitivities, not the other way round,
    # so that the JVP rule sees the vmap-s around simulate.
    run = with_sensitivities(_run, plan, compiled=_run_compiled, settings=settings)
    args = (params, scenario, noise, delay)
    if compile_cache.active() and not any(map(is_tracer, jax.tree.leaves(args))):
        # concrete inputs (nothing to differentiate or batch): the program may come whole from
        # the persistent cache that the CLI turned on (piezojax._xla.cache), the same values
        run = compile_cache.compiled(_run_compiled, args, name="simulate", static=(settings, plan),
                                     kwargs=dict(settings=settings, plan=plan))  # fmt: skip
    traj = run(*args)
    if check and not is_tracer(traj.nonfinite_step):
        check_finite(traj, params, settings)
    return traj


# --------------------------------------------------------------------------------------------
# Metrics sink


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
    gradient: Strategy = AUTO,
) -> dict[str, Array]:
    """Simulate like ``simulate`` and return the metrics of ``sim.metrics.OnlineMetrics`` (names
    ``METRIC_NAMES``; equal to ``trajectory_metrics`` of ``simulate`` on the same run) without
    storing the trajectory. ``noise_key=None`` (or ``noise_std = 0`` with ``noise_key=None``)
    means no measurement noise; otherwise sample n gets ``measurement_noise(noise_key,
    noise_std, n)``. ``block``: steps per hoisted block (default: the largest divisor of
    ``n_steps`` ≤ 100). ``checkpoint``: ``jax.checkpoint`` each block (memory $O(\\sqrt N)$ for
    reverse-mode gradients through long horizons; ``gradient=Reverse(checkpoint=True)`` does
    too). ``cap``: the smooth maximum uses $\\min(|e|/l,$ ``cap``$)$ (a bounded objective once
    the barrier is broken) over the samples with $t \\ge$ ``soft_after`` [s] (to look past the
    initial transient). ``delay``: the sensor delay in sample periods (``sim.loop.step``; needs
    ``settings.max_delay`` >= it, clipped to it under tracing; ``None`` = 0). ``u_limit`` [V]:
    the voltage limit of ``voltage_excess`` (``None``: no limit, 0). ``gradient``: as for
    ``simulate`` (by forward sensitivities the Jacobian kept is metrics x scalars). Jit it with
    ``settings`` static."""
    s = settings.replace(save=ONLINE_SIGNALS)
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
    run = with_sensitivities(_online_metrics, resolve(gradient, s), settings=s, **kw)
    return run(params, scenario, noise_std, noise_key, delay, u_limit)


def _online_metrics(params, scenario, noise_std, noise_key, delay, u_limit, *, settings, plan,
                    after, beta, block, checkpoint, cap, soft_after,
                    live=None) -> dict[str, Array]:  # fmt: skip
    """``online_metrics`` with its arguments checked and ``block`` chosen."""
    dtype = jnp.result_type(params.plant.p, scenario.f0)

    def noise_at(n):
        if noise_key is None:
            return jnp.zeros((), dtype)
        return measurement_noise(noise_key, noise_std, n, dtype)

    sink = OnlineMetrics(n_steps=settings.n_steps, period=settings.period,
                         l=params.controller.l, after=after, beta=beta, cap=cap,
                         soft_after=soft_after, u_limit=u_limit)  # fmt: skip
    _, past, acc, _, _ = drive(params, scenario, settings, plan, dtype=dtype,
                               acc0=sink.start(dtype), record=sink.record, noise=noise_at,
                               delay=delay, live=live, block=block,
                               checkpoint=checkpoint or plan.checkpoint)  # fmt: skip
    return sink.result(acc, finite=past.nonfinite_step < 0)


__all__ = ["Trajectory", "block_length", "drive", "online_metrics", "simulate", "step_function"]
