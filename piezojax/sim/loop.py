r"""The closed loop: plant, observer and controller as one pure step under ``lax.scan``.

``init(params, scenario, settings) -> carry`` and ``step(model, carry, inputs, settings) ->
(carry, outputs)`` in the spirit of optax's init/update; ``simulate`` scans the step over the time
grid. Batch with ``jax.vmap`` over any argument but ``settings`` (static, hashable).

Two loop modes (SPEC §5), chosen by ``SimSettings.mode``:

``"paper"``
    The published Simulink loop: one scan step is one solver step of ``dt`` (Dormand–Prince 5 =
    ode5 by default). The algebraic loop $v \leftrightarrow \hat h'$ is broken by one-step memories
    that hold, during the step $t_n \to t_{n+1}$, the value computed at $t_{n-1}$: the plant's $h'$
    clipped to ±``clip`` ($m_h$) and the observer's clipped $\hat h'$ ($m_{\hat h}$). The plant's
    $f'$ uses $m_h$; the observer's $\hat f'$ and the controller use $m_{\hat h}$; the observer's
    $\hat f'$, $\hat h'$ are clipped before integration; and, as in the published wiring (SPEC §3),
    the controller's "u" input reads $m_h$ instead of the voltage. $v$ is re-evaluated at every
    stage.

``"sampled"``
    A digital controller with period ``Ts`` and zero-order hold: at $t_k$ it reads the measured
    force, the voltage and the observer state, evaluates $\hat h'$ with the previous sample's
    $v_{k-1}$ (the only value it can know, which breaks the algebraic loop at the controller's
    period), computes $v_k$ and holds it; plant and observer are integrated exactly as written
    (no clips, no memories) with ``Ts/dt`` RK substeps in between.

State vector $z = (f, h, u, \hat f, \hat h, \hat\delta, \int e)$; units mN, mN-equivalent, V, …
A plant with internal states (``drive_plants``: plays, creep, a second pole) appends them
after these seven; its $h' = d_p v - Y'$ comes from them (the default path is unchanged).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir

from piezojax import limits
from piezojax._pytree import pytree_dataclass
from piezojax._xla import flags as xla_flags
from piezojax.gradients import sensitivity
from piezojax.models import nonsmooth
from piezojax.models.controllers import ControllerGains, control_law
from piezojax.models.observer import ObserverGains, observer_gain
from piezojax.models.params import ForceCoefficients, PlantParams, force_coefficients
from piezojax.models.plant import force_rate, hysteresis_rate
from piezojax.sim.integrate import rk_step, tableau

STATE_NAMES = ("f", "h", "u", "f_hat", "h_hat", "delta_hat", "int_e")

#: Every signal ``simulate`` can return, in the order of the CSV columns.
SIGNAL_NAMES = (
    "t", "f", "f_ref", "f_ref_rate", "e", "u", "u_dot", "h", "h_dot", "f_hat", "h_hat",
    "h_hat_dot", "delta", "delta_hat", "int_e", "sigma1_arg", "sigma1", "sigma2_arg", "sigma2",
)  # fmt: skip

MODES = ("paper", "sampled")
WIRINGS = ("published", "voltage")


@dataclasses.dataclass(frozen=True)
class SimSettings:
    r"""Static settings of a simulation (hashable: part of the ``jit`` cache key).

    ``t_end`` [s], ``dt`` [s] integration step, ``mode`` "paper" | "sampled", ``method`` "dopri5"
    | "rk4", ``Ts`` [s] controller period of the sampled mode (a multiple of ``dt``; default
    ``dt``), ``clip`` the published ±100 rate limit (paper mode), ``remat_step`` (default) makes
    reverse mode recompute each step from its start state instead of storing the step's
    intermediate values (``jax.checkpoint`` around ``step``: on XLA:CPU the gradient is 1.6-2x
    cheaper so; ``False`` stores them), ``checkpoint`` (opt-in, for long horizons) also
    checkpoints blocks of about $\sqrt N$ steps in ``simulate``, so that reverse mode stores
    $O(\sqrt N)$ loop states instead of $N$ (one more forward pass), ``hoist`` evaluates the signals on
    the whole grid before the scan (faster; ``False`` evaluates them inside the step, which keeps
    memory flat for large batches of distinct signals), ``save`` names the returned signals
    (``None`` = all of ``SIGNAL_NAMES``), ``wiring`` (paper mode only) "published" feeds the
    controller's "u" input from the delayed, clipped plant h' as the published model does
    (SPEC §3), "voltage" from the voltage u as the equations say (the sampled mode always does).
    ``max_delay`` (integer >= 0) the longest sensor delay, in sample periods ``period``, that a
    step can be asked for (input ``"delay"``): the length of the carry's buffer of past measured
    forces (0: no buffer, today's loop exactly). ``forward_sensitivity_max`` (integer >= 0;
    ``None``, the default, is 4 in the paper mode and 0 in the sampled mode): a derivative of
    ``simulate`` with respect to at most this many input scalars (counted per simulation, inside
    ``vmap``) is computed by forward sensitivities, one forward pass that carries one tangent
    per scalar, and reverse mode transposes only the resulting Jacobian of the returned signals
    (``piezojax.sensitivity``; on XLA:CPU 1.4-1.6x cheaper than the reverse pass for one or two
    scalars, about even for four at batch 64, measured in ``benchmarks/bench_simulate.py``); a
    gradient then holds (saved signals) x (scalars) numbers per step instead of the reverse
    pass's ~32; for a batch of more than 256 members (``sensitivity.CHUNK``) the pass runs in
    chunks of 256, whose working set stays in cache (at batch 1024 6.7 -> 3.1 forward passes
    for two scalars). ``forward_sensitivity_width`` (integer >= 0; ``None``, the default, is
    128 in the paper mode, 8 there with XLA:CPU's small-loop kernels on (``xla_flags``), and 0
    in the sampled mode): more scalars than that still take forward sensitivities while
    (scalars) x (batch) is at most this width and their Jacobian at most 2^24 numbers, the
    batch being the product of the ``vmap`` sizes around ``simulate`` (a ``vmap`` of a
    ``jit``-ed function that calls ``simulate`` is not seen: it counts as 1). Without the
    kernels, the gradient w.r.t. every parameter (33 scalars) at batch 1 takes so 0.66-0.81 of
    the reverse pass's time. ``checkpoint=True`` (which bounds the memory), or both at 0, use
    the reverse pass. The sampled mode's default is the reverse pass, which measured faster
    there (``sensitivity_limits``).
    """

    t_end: float = 10.0
    dt: float = 1e-3
    mode: str = "paper"
    method: str = "dopri5"
    Ts: float | None = None
    clip: float = 100.0
    checkpoint: bool = False
    remat_step: bool = True
    hoist: bool = True
    save: tuple[str, ...] | None = None
    wiring: str = "published"
    max_delay: int = 0
    forward_sensitivity_max: int | None = None
    forward_sensitivity_width: int | None = None

    def __post_init__(self):
        for name in ("max_delay", "forward_sensitivity_max", "forward_sensitivity_width"):
            d = getattr(self, name)
            if d is None and name != "max_delay":
                continue
            if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or d < 0:
                raise ValueError(f"simulation.{name} must be an integer >= 0, got {d!r}")
            object.__setattr__(self, name, int(d))
        if self.mode not in MODES:
            raise ValueError(f"simulation.mode must be one of {MODES}, got {self.mode!r}")
        tableau(self.method)
        for name in ("t_end", "dt", "clip"):
            x = getattr(self, name)
            if not (isinstance(x, (int, float)) and math.isfinite(x) and x > 0):
                raise ValueError(f"simulation.{name} must be a number > 0, got {x!r}")
        if self.Ts is not None:
            if not (isinstance(self.Ts, (int, float)) and math.isfinite(self.Ts) and self.Ts > 0):
                raise ValueError(f"simulation.Ts must be a number > 0, got {self.Ts!r}")
            if self.mode == "paper" and abs(self.Ts - self.dt) > 1e-12 * self.dt:
                raise ValueError("simulation.Ts applies to mode = 'sampled' only (paper: Ts = dt)")
            ratio = self.Ts / self.dt
            if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
                raise ValueError(f"simulation.Ts = {self.Ts} must be a multiple of dt = {self.dt}")
        n = self.t_end / self.period
        if abs(n - round(n)) > 1e-9 * n:
            raise ValueError(
                f"simulation.t_end = {self.t_end} must be a multiple of the step {self.period}"
            )
        if self.wiring not in WIRINGS:
            raise ValueError(f"simulation.wiring must be one of {WIRINGS}, got {self.wiring!r}")
        if self.save is not None:
            unknown = set(self.save) - set(SIGNAL_NAMES)
            if unknown:
                raise ValueError(f"unknown signals to save {sorted(unknown)}; know {SIGNAL_NAMES}")

    @property
    def sensitivity_limits(self) -> tuple[int, int]:
        """(``forward_sensitivity_max``, ``forward_sensitivity_width``) in effect: each as set,
        or where ``None`` the mode's default, (4, 128) in the paper mode and (0, 0), the reverse
        pass, in the sampled mode, where forward sensitivities measured slower in every
        benchmarked case. With XLA:CPU's small-loop kernels on
        (``xla_flags.small_loops_active``) the paper mode's width is 8 instead: the loop of one
        scenario is then one kernel, where a tangent costs its arithmetic, and the reverse pass
        is cheaper beyond about 8 scalars (docs/performance.md; the tables are in
        benchmarks/RESULTS.md). Read when the loop is differentiated, so that
        ``replace(mode=...)`` gets the new mode's defaults."""
        paper = self.mode == "paper"
        wide = 8 if xla_flags.small_loops_active() else 128
        m, w = self.forward_sensitivity_max, self.forward_sensitivity_width
        return (4 if paper else 0) if m is None else m, (wide if paper else 0) if w is None else w

    @property
    def period(self) -> float:
        """The time between two scan steps (samples): ``dt`` (paper) or ``Ts`` (sampled)."""
        return self.dt if self.Ts is None else self.Ts

    @property
    def substeps(self) -> int:
        return int(round(self.period / self.dt))

    @property
    def n_steps(self) -> int:
        """Scan steps; the trajectory has ``n_steps + 1`` samples (t = 0 … t_end)."""
        return int(round(self.t_end / self.period))

    def replace(self, **kw) -> SimSettings:
        return dataclasses.replace(self, **kw)


@pytree_dataclass
class LoopParams:
    """Everything the loop is parametrised by: the true ``plant``, the ``model`` that observer and
    controller assume (equal to the plant unless studying mismatch), the observer design gains
    and the controller gains (``controller.kind`` picks the law)."""

    plant: PlantParams
    model: PlantParams
    observer: ObserverGains
    controller: ControllerGains

    @classmethod
    def create(cls, plant, observer=None, controller=None, model=None) -> LoopParams:
        return cls(
            plant=plant,
            model=plant if model is None else model,
            observer=ObserverGains.create() if observer is None else observer,
            controller=ControllerGains.create() if controller is None else controller,
        )


@pytree_dataclass
class Scenario:
    """What the loop is asked to do: reference $f^d$ [mN], disturbance $\\delta$ [mN/s] (any
    signal of ``piezojax.signals``), the plant's initial force ``f0`` [mN] and hysteresis
    ``h0``, the observer's initial estimates (zero in the letter). The voltage starts at 0."""

    reference: object
    disturbance: object
    f0: Array
    h0: Array
    f_hat0: Array
    h_hat0: Array
    delta_hat0: Array

    @classmethod
    def create(cls, reference, disturbance, f0=1.5, h0=2.0, f_hat0=0.0, h_hat0=0.0,
               delta_hat0=0.0, dtype=None) -> Scenario:  # fmt: skip
        a = lambda x: jnp.asarray(x, dtype=dtype)  # noqa: E731
        return cls(reference, disturbance, a(f0), a(h0), a(f_hat0), a(h_hat0), a(delta_hat0))


@pytree_dataclass
class LoopModel:
    """What the step needs, derived once per simulation from ``LoopParams`` (``prepare``)."""

    plant: ForceCoefficients
    model: ForceCoefficients
    K: Array
    gains: ControllerGains


@pytree_dataclass
class LoopCarry:
    """The scan carry: state ``z`` (``STATE_NAMES``), the loop's memory ``mem`` (paper: $m_h$,
    $m_{\\hat h}$; sampled: $v_{k-1}$, 0), the step counter ``n`` and ``nonfinite_step`` (first
    step whose result was not finite, -1 if none; the state is frozen from then on). ``ybuf``
    [mN]: the true forces at the last ``max_delay`` sample times, newest first (``ybuf[k]`` =
    $f(t_n - (k+1)T)$ at step n; $f_0$ before t = 0); shape ``(max_delay,)``, empty when 0."""

    z: Array
    mem: Array
    n: Array
    nonfinite_step: Array
    ybuf: Array


@pytree_dataclass
class Trajectory:
    """Signals on the sample grid (``n_steps + 1`` samples) and the divergence record."""

    signals: dict
    nonfinite_step: Array

    def __getitem__(self, name: str) -> Array:
        return self.signals[name]


def prepare(params: LoopParams) -> LoopModel:
    """Hoist the scenario-independent work out of the step: $a_1 \\ldots a_5$ and $K$."""
    return LoopModel(
        plant=force_coefficients(params.plant),
        model=force_coefficients(params.model),
        K=observer_gain(params.observer),
        gains=params.controller,
    )


def init(params: LoopParams, scenario: Scenario, settings: SimSettings) -> LoopCarry:
    """The carry at t = 0 (u = 0, ∫e = 0, memories 0 as Simulink's Memory blocks)."""
    s = scenario
    dtype = jnp.result_type(s.f0, s.h0, params.plant.p)
    zero = jnp.zeros((), dtype)
    z = jnp.stack([s.f0, s.h0, zero, s.f_hat0, s.h_hat0, s.delta_hat0, zero]).astype(dtype)
    c = force_coefficients(params.plant)
    if _n_internal(c):  # a plant with internal states after the seven (drive_plants)
        z = jnp.concatenate([z, c.internal_state().astype(dtype)])
    return LoopCarry(
        z=z, mem=jnp.zeros(2, dtype), n=jnp.zeros((), jnp.int32),
        nonfinite_step=jnp.full((), -1, jnp.int32),
        ybuf=jnp.full((settings.max_delay,), s.f0, dtype),
    )  # fmt: skip


def stage_inputs(scenario: Scenario, n: Array, settings: SimSettings, dtype) -> dict:
    """The signals at every stage time of scan step ``n`` (or of an array of steps).

    Leaves have shape ``n.shape + (substeps, stages)``: times
    $t = n\\,T + j\\,\\Delta t + c_i \\Delta t$.
    """
    tab = tableau(settings.method)
    n = jnp.asarray(n)
    j = jnp.arange(settings.substeps, dtype=dtype)
    c = jnp.asarray(tab.c, dtype=dtype)
    t = (
        (n.astype(dtype) * settings.substeps)[..., None, None] + j[:, None] + c[None, :]
    ) * jnp.asarray(settings.dt, dtype)
    return dict(
        t=t,
        f_ref=scenario.reference.value(t).astype(dtype),
        f_ref_rate=scenario.reference.rate(t).astype(dtype),
        delta=scenario.disturbance.value(t).astype(dtype),
    )


def _signals(z, v, h_dot, h_hat_dot, w, aux):
    """The recorded signals: true force f and tracking error e = f - f^d (the controller sees the
    measurement f + noise, or f_hat with feedback = "estimate")."""
    f, h, u, fh, hh, dh, ie = (z[i] for i in range(7))
    e = f - w["f_ref"]
    return dict(
        t=w["t"], f=f, f_ref=w["f_ref"], f_ref_rate=w["f_ref_rate"], e=e, u=u, u_dot=v, h=h,
        h_dot=h_dot, f_hat=fh, h_hat=hh, h_hat_dot=h_hat_dot, delta=w["delta"], delta_hat=dh,
        int_e=ie, **aux,
    )  # fmt: skip


def _materialize(pred: Array, x, primal: bool | str = True, tangent: bool = True):
    """``x`` unchanged, behind a ``lax.cond`` that XLA cannot fuse through (performance only).

    XLA:CPU fuses a whole Dormand-Prince step into elementwise loops that recompute every shared
    subexpression once per consumer: the control law (two tanh, two divides) once per state
    component, and each stage once per later stage. Passing a value through a conditional on an
    always-true, run-time ``pred`` (the step counter, not batched under ``vmap``) makes it
    materialize once; the values are untouched.

    ``primal`` puts the barrier in the forward program, ``tangent`` in the linearised (and so
    the transposed, reverse-mode) program; a custom JVP separates the two. ``primal =
    "differentiated"`` puts it in the forward program only where that is differentiated (the
    primal half of a JVP, which is also what ``remat_step`` recomputes in the reverse pass),
    so that a plain simulation does not see it. Where each goes in the paper step
    (``_paper_step``) was measured with ``benchmarks/bench_simulate.py``: the control law's
    output v in both; each stage's derivative in the forward, and in the tangent only without
    ``remat_step``; each stage's state in the tangent, which keeps the reverse pass from
    recomputing the stage combinations per cotangent (value_and_grad at batch 64 with
    checkpoint: 2.4x faster than without that barrier), and in the differentiated forward, so
    that the recomputed step writes the seven stage values as one loop instead of one each
    (value_and_grad w.r.t. k1, k2 at batch 64: 488-520 -> 436-444 ms; batch 1 and the plain
    forward unchanged).

    Several values of one shape pass a barrier as one stacked array (XLA:CPU has no
    multi-output fusion, so each separate value would be its own loop), under ``vmap`` a
    (k, batch) array so that each value stays contiguous. The barrier is a primitive
    (``_barrier_p``) with its own batching, JVP and transpose rules, so the stacking holds in
    whichever order ``vmap`` and reverse mode reach it (a ``jnp.stack`` inside the batched
    function would give (batch, k): measured slower at batch 64; a custom ``vmap`` rule is not
    transposed). Measured (value_and_grad of the ISE w.r.t. k1, k2, 10 s): forward at batch 1
    40 -> 26 ms, at batch 64 99 -> 86 ms; gradient at batch 1 149 -> 101 ms, at batch 64
    unchanged within noise.
    """
    if primal == "differentiated":
        if not tangent:
            raise ValueError("primal='differentiated' bars the tangent too")
        return _identity_barred_tangent(x, pred, True)
    if primal and tangent:
        return _fusion_barrier(x, pred)
    if primal:
        return _identity_plain_tangent(x, pred)
    if tangent:
        return _identity_barred_tangent(x, pred, False)
    return x


def _cond_identity(x, pred):
    return jax.lax.cond(pred, lambda a: a, lambda a: jax.tree.map(jnp.zeros_like, a), x)


def _stacked_barrier(xs, pred) -> list:
    """``xs`` through one conditional: stacked along a new leading axis where there are several
    of one shape and dtype (one loop writes them all), else as a tuple."""
    xs = tuple(xs)
    if len(xs) > 1 and len({(jnp.shape(a), jnp.result_type(a)) for a in xs}) == 1:
        return list(_cond_identity(jnp.stack(xs), pred))
    return list(_cond_identity(xs, pred))


# The barrier as a primitive, so that it batches (stacking the batched values as a (k, batch)
# array: each value contiguous) and transposes (the barrier on the cotangents) by its own rules,
# in whichever order vmap and reverse mode reach it.
_barrier_p = Primitive("piezojax_fusion_barrier")
_barrier_p.multiple_results = True
_barrier_p.def_impl(lambda *args: _stacked_barrier(args[:-1], args[-1]))
_barrier_p.def_abstract_eval(lambda *avals: list(avals[:-1]))
mlir.register_lowering(
    _barrier_p,
    mlir.lower_fun(lambda *args: _stacked_barrier(args[:-1], args[-1]), multiple_results=True),
)


def _barrier_jvp(primals, tangents):
    tangents = [ad.instantiate_zeros(t) for t in tangents[:-1]]
    return _barrier_p.bind(*primals), _barrier_p.bind(*tangents, primals[-1])


def _barrier_transpose(cts, *args):
    """The barrier on the cotangents of the linear inputs (the others get none)."""
    *xs, pred = args
    linear = [ad.is_undefined_primal(x) for x in xs]
    cts = [ad.instantiate_zeros(c) for c, lin in zip(cts, linear, strict=True) if lin]
    out = iter(_barrier_p.bind(*cts, pred) if cts else ())
    return [next(out) if lin else None for lin in linear] + [None]


def _barrier_batch(args, dims):
    *xs, pred = args
    *x_dims, pred_dim = dims
    if pred_dim is not None:  # not the loop's case (its predicate is the unbatched counter)
        size = pred.shape[pred_dim]
        xs = [batching.bdim_at_front(x, d, size) for x, d in zip(xs, x_dims, strict=True)]
        pred = batching.bdim_at_front(pred, pred_dim, size)
        return list(jax.vmap(lambda p, *a: _stacked_barrier(a, p))(pred, *xs)), [0] * len(xs)
    # Bound again on the batched values, so that an enclosing vmap reaches this rule too (the
    # values are stacked where the barrier is lowered). Unbatched values stay so (a custom JVP
    # whose primal output is unbatched needs its tangent unbatched too); a batched one gets its
    # batch axis last where that is its longest axis, else first, so that the longest axis is
    # the contiguous one: one vmap gives (batch,) values, stacked (k, batch); the forward
    # sensitivities' tangents (a vmap inside the rule) under a batch vmap give (tangent,
    # batch) instead of (batch, tangent) (value_and_grad w.r.t. k1, k2 at batch 64:
    # 3.66 -> 2.75 forward passes).
    moved, out_dims = [], []
    for x, d in zip(xs, x_dims, strict=True):
        if d is None:
            moved.append(x)
            out_dims.append(None)
            continue
        x = jnp.moveaxis(x, d, -1)
        at = x.ndim - 1 if x.shape[-1] >= max(x.shape[:-1], default=0) else 0
        moved.append(jnp.moveaxis(x, -1, at))
        out_dims.append(at)
    return _barrier_p.bind(*moved, pred), out_dims


ad.primitive_jvps[_barrier_p] = _barrier_jvp
ad.primitive_transposes[_barrier_p] = _barrier_transpose
batching.primitive_batchers[_barrier_p] = _barrier_batch


def _fusion_barrier(x, pred):
    """The pytree ``x`` unchanged, through ``_barrier_p``."""
    leaves, tree = jax.tree.flatten(x)
    return jax.tree.unflatten(tree, _barrier_p.bind(*leaves, pred))


@jax.custom_jvp
def _identity_plain_tangent(x, pred):
    return _fusion_barrier(x, pred)


@_identity_plain_tangent.defjvp
def _identity_plain_tangent_jvp(primals, tangents):
    (x, pred), (dx, _) = primals, tangents
    return _fusion_barrier(x, pred), dx


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def _identity_barred_tangent(x, pred, bar_primal: bool):
    """``x``; differentiated, the tangent passes the barrier, and the primal too if
    ``bar_primal``."""
    return x


@_identity_barred_tangent.defjvp
def _identity_barred_tangent_jvp(bar_primal, primals, tangents):
    (x, pred), (dx, _) = primals, tangents
    return (_fusion_barrier(x, pred) if bar_primal else x), _fusion_barrier(dx, pred)


def _measurement(carry: LoopCarry, delay, settings: SimSettings):
    """``(f(t_n - dT) [mN], d == 0)`` for the step's delay d (the held sample and whether the
    sensor sees the current force instead), or ``None`` when ``max_delay = 0`` (no buffer)."""
    if settings.max_delay == 0 or delay is None:
        return None
    d = jnp.clip(jnp.asarray(delay, jnp.int32), 0, settings.max_delay)
    return carry.ybuf[jnp.maximum(d - 1, 0)], d == 0


def _sense(f, held, noise):
    """y = f + noise, or the delayed sample + noise when ``held`` = (sample, is_zero_delay)."""
    if held is None:
        return f + noise
    y_old, now = held
    return jnp.where(now, f, y_old) + noise


def _n_internal(c) -> int:
    """Internal hysteresis states of the plant after the loop's seven (0: classical plants;
    ``drive_plants``: plays, creep, poles)."""
    return getattr(c, "n_internal", 0)


def _plant_h_rate(c, h, u, v, x):
    """$(h', x')$ of the true plant: Bouc-Wen (``x`` is None) or a plant with internal states."""
    if x is None:
        return hysteresis_rate(c, h, v), None
    return c.rates(x, u, v)


def _paper_step(m: LoopModel, carry: LoopCarry, w: dict, noise, settings: SimSettings,
                held=None):  # fmt: skip
    full_state = m.gains.kind == "blf_full_state"
    estimate_fb = m.gains.feedback == "estimate"
    m_h, m_hh = carry.mem[0], carry.mem[1]
    lim = settings.clip
    K = m.K
    pred = carry.n >= 0
    dz_tangent = not settings.remat_step  # see _materialize
    # The published wiring feeds the controller's "u" input from m_h (SPEC §3).
    u_in = (lambda u: u) if settings.wiring == "voltage" else (lambda u: m_h)

    # The state travels through the stages as a tuple of 7 scalars (under vmap: 7 contiguous
    # batch vectors), not a stacked (7,) array; see _materialize for why v and dz are barriered.
    n_x = _n_internal(m.plant)

    def field(z, wi):
        z = _materialize(pred, z, primal="differentiated")
        f, h, u, fh, hh, dh, ie = z[:7]
        x = z[7] if n_x else None
        y = _sense(f, held, noise)
        fb = fh if estimate_fb else y
        e = fb - wi["f_ref"]
        if full_state:
            est = dict(h=h, h_rate=m_h, delta=wi["delta"])
        else:
            est = dict(h=hh, h_rate=m_hh, delta=dh)
        v, aux = control_law(
            m.gains, m.model, e=e, f=fb, u=u_in(u), f_ref_rate=wi["f_ref_rate"], int_e=ie, **est
        )
        v = _materialize(pred, v)
        h_dot, x_dot = _plant_h_rate(m.plant, h, u, v, x)
        f_dot = force_rate(m.plant, f, u, v, m_h, h, wi["delta"])
        eps = fh - y
        hh_dot = nonsmooth.clip(hysteresis_rate(m.model, hh, v) - K[1] * eps, lim)
        fh_dot = nonsmooth.clip(force_rate(m.model, fh, u, v, m_hh, hh, dh) - K[0] * eps, lim)
        dh_dot = -K[2] * eps
        dz = (f_dot, h_dot, v, fh_dot, hh_dot, dh_dot, y - wi["f_ref"])
        dz = _materialize(pred, dz + ((x_dot,) if n_x else ()), tangent=dz_tangent)
        return dz, _signals(z, v, h_dot, hh_dot, wi, aux)

    w0 = jax.tree.map(lambda a: a[0], w)
    z0 = tuple(carry.z[i] for i in range(7)) + ((carry.z[7:],) if n_x else ())
    z_new, out = rk_step(field, z0, settings.dt, w0, tableau(settings.method))
    z_new = jnp.concatenate([jnp.stack(z_new[:7]), z_new[7]]) if n_x else jnp.stack(z_new)
    mem_new = jnp.stack([nonsmooth.clip(out["h_dot"], lim), out["h_hat_dot"]])
    return z_new, mem_new, out


def _sampled_step(m: LoopModel, carry: LoopCarry, w: dict, noise, settings: SimSettings,
                  held=None):  # fmt: skip
    full_state = m.gains.kind == "blf_full_state"
    estimate_fb = m.gains.feedback == "estimate"
    K = m.K
    v_prev = carry.mem[0]
    z = carry.z
    n_x = _n_internal(m.plant)
    f, h, u, fh, hh, dh, ie = (z[i] for i in range(7))
    x = z[7:] if n_x else None
    wk = jax.tree.map(lambda a: a[0, 0], w)
    y = _sense(f, held, noise)
    fb = fh if estimate_fb else y
    e = fb - wk["f_ref"]
    eps = fh - y
    hh_dot_est = hysteresis_rate(m.model, hh, v_prev) - K[1] * eps
    if full_state:
        est = dict(h=h, h_rate=_plant_h_rate(m.plant, h, u, v_prev, x)[0], delta=wk["delta"])
    else:
        est = dict(h=hh, h_rate=hh_dot_est, delta=dh)
    v, aux = control_law(
        m.gains, m.model, e=e, f=fb, u=u, f_ref_rate=wk["f_ref_rate"], int_e=ie, **est
    )

    # Each stage's state and derivative pass a barrier in the differentiated programs only
    # (_materialize): it made every benchmarked reverse pass of the sampled mode cheaper. The
    # plain simulation has none: there it sped up large batches but slowed batch 1
    # (docs/performance.md, benchmarks/RESULTS.md).
    pred = carry.n >= 0

    def field(zs, wi):
        zs = _materialize(pred, zs, primal="differentiated")
        f, h, u, fh, hh, dh, ie = (zs[i] for i in range(7))
        ys = _sense(f, held, noise)
        h_dot, x_dot = _plant_h_rate(m.plant, h, u, v, zs[7:] if n_x else None)
        f_dot = force_rate(m.plant, f, u, v, h_dot, h, wi["delta"])
        eps = fh - ys
        hh_dot = hysteresis_rate(m.model, hh, v) - K[1] * eps
        fh_dot = force_rate(m.model, fh, u, v, hh_dot, hh, dh) - K[0] * eps
        dz = jnp.stack([f_dot, h_dot, jnp.broadcast_to(v, f.shape), fh_dot, hh_dot,
                        -K[2] * eps, ys - wi["f_ref"]])  # fmt: skip
        dz = jnp.concatenate([dz, x_dot]) if n_x else dz
        return _materialize(pred, dz, primal="differentiated"), None

    tab = tableau(settings.method)

    def substep(zs, wj):
        return rk_step(field, zs, settings.dt, wj, tab)[0], None

    z_new, _ = jax.lax.scan(substep, z, w)
    out = _signals(z, v, _plant_h_rate(m.plant, h, u, v, x)[0], hh_dot_est, wk, aux)
    mem_new = jnp.stack([v, jnp.zeros_like(v)])
    return z_new, mem_new, out


def step(
    model: LoopModel, carry: LoopCarry, inputs: dict, settings: SimSettings
) -> tuple[LoopCarry, dict]:
    """Advance the loop by one sample period; return the new carry and the signals at its start.

    ``inputs`` holds the signals at the stage times of this step (``stage_inputs``) and the
    measurement ``noise`` [mN] added to f over the step, and optionally the sensor ``delay``
    (int32 scalar, in sample periods, 0 ≤ delay ≤ ``settings.max_delay``; default 0; clipped to
    that range under tracing). With ``max_delay > 0`` and delay d > 0 the observer and the
    controller see $y = f(t_n - dT) + \text{noise}$ held over the whole step (every RK stage
    and substep); d = 0 is the undelayed loop ($y = f$ + noise at every stage). After the step
    the buffer shifts in the true $f(t_n)$. A step whose new state is not finite is not taken:
    the state freezes and ``nonfinite_step`` records it. With ``settings.remat_step`` reverse mode
    stores only the step's arguments and recomputes the rest (``SimSettings``).
    """
    if settings.remat_step:
        # Inside a scan, CSE cannot merge the recomputation away, so JAX's barrier against it is
        # optional (jax.checkpoint docs). Measured (bench_simulate, value_and_grad at batch 1,
        # 10 s): without it the paper loop's gradient is about 17 % cheaper, the sampled loop's
        # about 50 % dearer, so it is dropped for the paper mode only.
        run = jax.checkpoint(functools.partial(_step, settings=settings),
                             prevent_cse=settings.mode != "paper")  # fmt: skip
        return run(model, carry, inputs)
    return _step(model, carry, inputs, settings)


def _step(model: LoopModel, carry: LoopCarry, inputs: dict, settings: SimSettings):
    """``step`` without its checkpoint (``settings.remat_step`` still places the paper step's
    tangent barriers)."""
    noise = inputs["noise"]
    w = {k: v for k, v in inputs.items() if k not in ("noise", "delay")}
    delay = inputs.get("delay", jnp.zeros((), jnp.int32))
    held = _measurement(carry, delay, settings)
    if settings.mode == "paper":
        z_new, mem_new, out = _paper_step(model, carry, w, noise, settings, held)
    else:
        z_new, mem_new, out = _sampled_step(model, carry, w, noise, settings, held)
    alive = carry.nonfinite_step < 0
    ok = jnp.all(jnp.isfinite(z_new)) & jnp.all(jnp.isfinite(mem_new))
    keep = alive & ok
    new = LoopCarry(
        z=jnp.where(keep, z_new, carry.z),
        mem=jnp.where(keep, mem_new, carry.mem),
        n=carry.n + 1,
        nonfinite_step=jnp.where(alive & ~ok, carry.n, carry.nonfinite_step),
        ybuf=_shift(carry, keep),
    )
    names = SIGNAL_NAMES if settings.save is None else settings.save
    return new, {k: out[k] for k in names}


def _shift(carry: LoopCarry, keep) -> Array:
    """The buffer after a step: the true f(t_n) in front, the oldest sample dropped."""
    if carry.ybuf.shape[0] == 0:
        return carry.ybuf
    new = jnp.concatenate([carry.z[:1], carry.ybuf[:-1]])
    return jnp.where(keep, new, carry.ybuf)


def _simulate(params: LoopParams, scenario: Scenario, settings: SimSettings, noise,
              delay=None) -> Trajectory:  # fmt: skip
    """The compiled loop (``_run_compiled``) inside the custom JVP of ``with_sensitivities``,
    not the other way round, so that the JVP rule sees the ``vmap``-s around ``simulate``."""
    return with_sensitivities(_run, settings, compiled=_run_compiled)(params, scenario, noise,
                                                                       delay)  # fmt: skip


def with_sensitivities(impl, settings: SimSettings, compiled=None, **kw):
    """``partial(compiled or impl, settings=settings, **kw)``, differentiated by forward
    sensitivities for few enough scalars (``SimSettings.forward_sensitivity_max`` and
    ``forward_sensitivity_width``; ``sensitivity``), else by the reverse pass through ``impl``
    (always with ``checkpoint``, whose point is the reverse pass's memory). Their forward
    program takes the barrier placement of ``remat_step=False``: forward mode wants the stage
    derivatives' tangents barred and has no use for the rematerialisation (the values are the
    same)."""
    run = functools.partial(compiled or impl, settings=settings, **kw)
    forward = functools.partial(impl, settings=settings.replace(remat_step=False), **kw)

    def plain(live):
        return functools.partial(impl, settings=settings, live=live, **kw)

    off = settings.checkpoint
    n_max, width = settings.sensitivity_limits
    return sensitivity.forward_sensitive(
        run, 0 if off else n_max, forward, width=0 if off else width, jvp_for=plain,
    )  # fmt: skip


def _run(params: LoopParams, scenario: Scenario, noise, delay,
         settings: SimSettings, live=None) -> Trajectory:  # fmt: skip
    dtype = jnp.result_type(params.plant.p, scenario.f0)
    packed, unpack = pack_model(params, live)
    carry = init(params, scenario, settings)
    N = settings.n_steps
    steps = jnp.arange(N + 1, dtype=jnp.int32)
    noise = jnp.zeros(N + 1, dtype) if noise is None else jnp.asarray(noise, dtype)

    def body(c, x):
        n, nz = x[0], x[1]
        inp = x[2] if settings.hoist else stage_inputs(scenario, n, settings, dtype)
        inp = dict(inp, noise=nz)
        if settings.max_delay > 0:
            inp["delay"] = jnp.zeros((), jnp.int32) if delay is None else delay
        return step(unpack(packed), c, inp, settings)

    if settings.hoist:
        grid = stage_inputs(scenario, steps, settings, dtype)
        xs = (steps, noise, grid)
    else:
        xs = (steps, noise, None)
    head = jax.tree.map(lambda a: a[:N], xs)
    tail = jax.tree.map(lambda a: a[N], xs)
    if settings.checkpoint:
        carry, out = _checkpointed_scan(body, carry, head, N)
    else:
        carry, out = jax.lax.scan(body, carry, head)
    # The last sample (t = t_end): evaluate the step's outputs from the final state.
    _, last = body(carry, tail)
    signals = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), out, last)
    return Trajectory(signals=signals, nonfinite_step=carry.nonfinite_step)


_run_compiled = jax.jit(_run, static_argnames=("settings",))


def pack_model(params: LoopParams, live=None):
    """``prepare(params)`` as (packed, unpack): ``unpack(packed)`` is the ``LoopModel``, its
    float leaves that the perturbed inputs ``live`` reach (one bool per leaf of the arguments
    whose first is ``params``; ``None``: none) packed into one vector.

    For the reverse pass (``with_sensitivities``): the loop's constants are its scan's, and
    reverse mode accumulates the cotangent of each in the backward scan's carry, one loop per
    leaf and step on XLA:CPU, plus a reduction over the batch per step for a constant shared
    by a ``vmap``-ed batch. One vector of the perturbed ones is one accumulation, batched as a
    whole where any of them is (its shared entries are summed once, after the loop).
    Measured (the reverse pass of bench_simulate's ISE, 10 s, alternating runs):
    value_and_grad w.r.t. every parameter 6.5-7.6 -> 5.0-6.2 forward passes at batch 1,
    11-14 -> 7.8-9.0 at batch 64; w.r.t. (k1, k2) unchanged. The forward sensitivities do
    not take it (every parameter packed: 4.4-4.6 against 3.6-3.8 at batch 1), nor does the
    plain simulation (packed shared constants are batched: +15 % at batch 64)."""
    leaves, treedef = jax.tree.flatten(prepare(params))
    idx = []
    if live is not None:
        hit = sensitivity.reached(prepare, (params,), live[: len(jax.tree.leaves(params))])
        idx = [i for i, (x, h) in enumerate(zip(leaves, hit, strict=True))
               if h and jnp.issubdtype(jnp.result_type(x), jnp.inexact)]  # fmt: skip
        if idx:  # one dtype per vector: the widest, the others stay apart
            dtype = jnp.result_type(*(leaves[i] for i in idx))
            idx = [i for i in idx if jnp.result_type(leaves[i]) == dtype]
    if len(idx) < 2:
        return leaves, lambda ls: jax.tree.unflatten(treedef, ls)
    offsets = np.cumsum([0] + [int(np.size(leaves[i])) for i in idx])
    slot = {i: k for k, i in enumerate(idx)}  # leaf index -> its block of the vector
    vector = jnp.concatenate([jnp.ravel(leaves[i]) for i in idx])
    rest = [x for i, x in enumerate(leaves) if i not in slot]

    def unpack(packed):
        vector, rest = packed
        others = iter(rest)
        out = [vector[offsets[slot[i]] : offsets[slot[i] + 1]].reshape(np.shape(x))
               if i in slot else next(others) for i, x in enumerate(leaves)]  # fmt: skip
        return jax.tree.unflatten(treedef, out)

    return (vector, rest), unpack


def checkpoint_block(n_steps: int) -> int:
    """Steps per checkpointed block of ``SimSettings.checkpoint``: $\\lceil\\sqrt{N}\\rceil$."""
    return max(1, math.isqrt(max(n_steps - 1, 0)) + 1)


def _checkpointed_scan(body, carry, xs, n_steps: int):
    """``lax.scan(body, carry, xs)`` as a scan over ``jax.checkpoint``-ed blocks of
    b = ``checkpoint_block(n_steps)`` steps (and one shorter block for the remainder): reverse
    mode stores the loop state at block starts only and recomputes each block once, so it holds
    O(N/b + b) states for N steps instead of N."""
    b = checkpoint_block(n_steps)
    n_blocks, rest = divmod(n_steps, b)

    @jax.checkpoint
    def block(c, x):
        return jax.lax.scan(body, c, x)

    main = jax.tree.map(lambda a: a[: n_blocks * b].reshape((n_blocks, b) + a.shape[1:]), xs)
    carry, out = jax.lax.scan(block, carry, main)
    out = jax.tree.map(lambda a: a.reshape((n_blocks * b,) + a.shape[2:]), out)
    if rest:
        carry, tail = block(carry, jax.tree.map(lambda a: a[n_blocks * b :], xs))
        out = jax.tree.map(lambda a, t: jnp.concatenate([a, t]), out, tail)
    return carry, out


class SimulationDiverged(RuntimeError):
    """The closed loop's state became non-finite; the message says when and what."""


def simulation_bytes(settings: SimSettings, itemsize: int = 8, batch: int = 1) -> int:
    """An upper bound of the memory [bytes] that ``simulate`` allocates for ``batch`` runs:
    per sample, the saved signals three times (the scan's output, its concatenation with the
    last sample, and the table a caller stacks to write them, as ``io.write_csv`` does), the
    hoisted stage inputs (4 signals x substeps x stages) and the noise, in ``itemsize`` bytes
    each, plus the int32 step index. The CPU backend's own buffers are not counted."""
    n_saved = len(SIGNAL_NAMES if settings.save is None else settings.save)
    hoisted = 4 * settings.substeps * tableau(settings.method).stages if settings.hoist else 0
    per_sample = itemsize * (3 * n_saved + hoisted + 1) + 4
    return int(batch) * (settings.n_steps + 1) * per_sample


def check_simulation_size(settings: SimSettings, itemsize: int = 8, batch: int = 1) -> None:
    """Raise ``limits.TooLarge`` (a ``ValueError``), naming ``simulation.t_end``, if the
    trajectory of ``simulate`` would not fit in memory (``simulation_bytes`` against
    ``limits.available_memory``) or its steps would overflow the int32 step counter."""
    N = settings.n_steps
    what = (f"'simulation.t_end' = {settings.t_end:g} s ({N:.3g} steps of {settings.period:g} s, "
            f"{len(SIGNAL_NAMES if settings.save is None else settings.save)} saved signals"
            + (f", batch {batch}" if batch != 1 else "") + ")")  # fmt: skip
    remedy = ("use a shorter t_end or a larger dt, or compute the metrics only, whose memory "
              "does not grow with t_end: a one-draw sweep ([sweep] draws = 1, piezojax sweep)")  # fmt: skip
    limits.check_memory(simulation_bytes(settings, itemsize, batch), what, remedy)
    limits.check_int32(N + 1, what, "use a shorter t_end or a larger dt")


def simulate(
    params: LoopParams,
    scenario: Scenario,
    settings: SimSettings = SimSettings(),
    noise: Array | None = None,
    check: bool = True,
    delay: int | Array | None = None,
) -> Trajectory:
    """Simulate the closed loop on $t \\in [0, t_\\text{end}]$; samples every ``settings.period``.

    ``noise``: optional measurement noise [mN], shape ``(n_steps + 1,)``, held over each step.
    Pure and jitted; ``vmap`` and ``grad`` through it freely. With ``check=True`` and concrete
    (untraced) results, a divergence raises ``SimulationDiverged`` saying when and what; under
    a transformation (or with ``check=False``) read ``traj.nonfinite_step`` (-1 = finite).
    ``delay``: the sensor delay in sample periods (``step``), an integer
    0 ≤ delay ≤ ``settings.max_delay`` (``None`` = 0); may be traced (``vmap`` over delays).
    A trajectory that would not fit in memory is refused before it is allocated
    (``check_simulation_size``: ``limits.TooLarge``, a ``ValueError`` naming ``t_end``).
    """
    if delay is not None and not isinstance(delay, jax.core.Tracer):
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
    # refuse, before anything is allocated, a trajectory that cannot fit (a vmap around this
    # call is not seen: the check is for one run, which a batch needs at least)
    check_simulation_size(settings, jnp.dtype(jnp.result_type(params.plant.p)).itemsize)
    traj = _simulate(params, scenario, settings, noise, delay)
    if check and not isinstance(traj.nonfinite_step, jax.core.Tracer):
        check_finite(traj, params, settings)
    return traj


def check_finite(traj: Trajectory, params: LoopParams, settings: SimSettings) -> None:
    """Raise ``SimulationDiverged`` if ``traj`` records a non-finite step (unbatched only)."""
    bad = np.asarray(traj.nonfinite_step)
    if bad.ndim or int(bad) < 0:
        if bad.ndim and np.any(bad >= 0):
            idx = np.flatnonzero(bad.reshape(-1) >= 0)
            raise SimulationDiverged(
                f"{idx.size} of {bad.size} simulations became non-finite (first: batch index "
                f"{idx[0]} at step {int(bad.reshape(-1)[idx[0]])})"
            )
        return
    n = int(bad)
    t = n * settings.period
    sig = {k: np.asarray(v)[n] for k, v in traj.signals.items()}
    last = ", ".join(f"{k} = {sig[k]:.4g}" for k in ("f", "e", "u", "u_dot", "h") if k in sig)
    why = []
    if "e" in traj.signals:
        e = np.abs(np.asarray(traj.signals["e"])[: n + 1])
        l = float(params.controller.l)
        over = np.flatnonzero(e >= l)
        if params.controller.kind.startswith("blf") and over.size:
            why.append(
                f"|e| first reached the barrier l = {l} at t = {over[0] * settings.period:.4g} s, "
                "where (l^2 - e^2) changes sign and the law pushes the wrong way"
            )
    why.append(f"try a smaller dt (now {settings.dt}) or check the gains")
    raise SimulationDiverged(
        f"the closed loop became non-finite in the step from t = {t:.6g} s (step {n}); "
        f"last finite values: {last}; " + "; ".join(why)
    )
