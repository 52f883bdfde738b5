r"""The closed loop: plant, observer and controller as one pure step under ``lax.scan``.

``init(params, scenario, settings) -> carry`` and ``step(model, carry, inputs, settings) ->
(carry, outputs)`` in the spirit of optax's init/update; ``sim.run.simulate`` scans the step
over the time grid. Batch with ``jax.vmap`` over any argument but ``settings`` (static,
hashable). The step is the equations of SPEC §1-5 and nothing else: where a compiler wants a
value materialised, the step offers it to a named hook (``sim.hooks``: the identity unless the
scan driver supplies other hooks).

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
    (no clips, no memories) with ``Ts/dt`` RK substeps in between. With ``measurement =
    "continuous"`` (default) the observer and $\int e$ see the measured force at every solver
    stage; with ``"held"`` they see what firmware sees (SPEC §5): the controller is
    ``sim.digital.controller_step``, which reads $y_k$, $f^d(t_k)$, $f^{d\prime}(t_k)$ once per
    period and integrates its own states (observer, $\int e$, the voltage u) with them held,
    while the plant is integrated continuously with $v_k$ held.

State vector $z = (f, h, u, \hat f, \hat h, \hat\delta, \int e)$; units mN, mN-equivalent, V, …
A plant with internal states (``models.drive_plants``: plays, creep, a second pole) appends them
after these seven; its $h' = d_p v - Y'$ comes from them (the default path is unchanged).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from piezojax._pytree import pytree_dataclass
from piezojax.models import nonsmooth
from piezojax.models.controllers import ControllerGains, control_law
from piezojax.models.observer import ObserverGains, observer_gain
from piezojax.models.params import ForceCoefficients, PlantParams, force_coefficients
from piezojax.models.plant import force_rate, hysteresis_rate
from piezojax.models.signals import grid_tables, values_on_steps
from piezojax.sim.digital import ControllerState, check_digital, controller_update, params_of
from piezojax.sim.hooks import NO_HOOKS, Hooks
from piezojax.sim.integrate import rk_step, tableau
from piezojax.sim.settings import SimSettings

STATE_NAMES = ("f", "h", "u", "f_hat", "h_hat", "delta_hat", "int_e")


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


def _stage_offsets(settings: SimSettings) -> tuple[np.ndarray, float]:
    """The stage times of a step as offsets in steps (static), and the step's period [s]."""
    tab = tableau(settings.method)
    offsets = (np.arange(settings.substeps)[:, None] + np.asarray(tab.c)) / settings.substeps
    return offsets, settings.substeps * settings.dt


def stage_tables(scenario: Scenario, steps: int, settings: SimSettings, dtype):
    """What ``stage_inputs`` computes for blocks of ``steps`` consecutive steps that depends on
    the scenario alone (``signals.grid_tables`` of its disturbance; ``None`` if nothing):
    computed once, passed to ``stage_inputs(..., tables=...)`` of every block."""
    offsets, T = _stage_offsets(settings)
    return grid_tables(scenario.disturbance, T, offsets, steps, dtype)


def stage_inputs(scenario: Scenario, n: Array, settings: SimSettings, dtype, tables=None) -> dict:
    """The signals at every stage time of scan step ``n`` (or of an array of steps).

    Leaves have shape ``n.shape + (substeps, stages)``: times
    $t = n\\,T + j\\,\\Delta t + c_i \\Delta t$. The disturbance is evaluated through
    ``signals.values_on_steps`` (its ``value_on_steps`` on a vector of consecutive steps,
    equal to ``value(t)`` to rounding). ``tables``: ``stage_tables(scenario, len(n), ...)``,
    for ``n`` consecutive steps (the caller's promise: not checked).
    """
    tab = tableau(settings.method)
    n = jnp.asarray(n)
    j = jnp.arange(settings.substeps, dtype=dtype)
    c = jnp.asarray(tab.c, dtype=dtype)
    t = (
        (n.astype(dtype) * settings.substeps)[..., None, None] + j[:, None] + c[None, :]
    ) * jnp.asarray(settings.dt, dtype)
    # the same times as (step, offset in steps), for a signal that evaluates faster on a grid
    offsets, T = _stage_offsets(settings)
    delta = values_on_steps(scenario.disturbance, t, n, T, offsets, tables)
    return dict(
        t=t,
        f_ref=scenario.reference.value(t).astype(dtype),
        f_ref_rate=scenario.reference.rate(t).astype(dtype),
        delta=delta.astype(dtype),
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
                held, hook):  # fmt: skip
    r"""SPEC §5's paper loop: one ``settings.method`` step of ``dt``, the algebraic loop broken
    by the memories $m_h$, $m_{\hat h}$ of the previous step (module docstring)."""
    full_state = m.gains.kind == "blf_full_state"
    estimate_fb = m.gains.feedback == "estimate"
    m_h, m_hh = carry.mem[0], carry.mem[1]
    lim = settings.clip
    K = m.K
    # The published wiring feeds the controller's "u" input from m_h (SPEC §3).
    u_in = (lambda u: u) if settings.wiring == "voltage" else (lambda u: m_h)

    # The state travels through the stages as a tuple of 7 scalars (under vmap: 7 contiguous
    # batch vectors), not a stacked (7,) array, so that each component stays contiguous.
    n_x = _n_internal(m.plant)

    def field(z, wi):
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
        v = hook.control(v)
        h_dot, x_dot = _plant_h_rate(m.plant, h, u, v, x)
        f_dot = force_rate(m.plant, f, u, v, m_h, h, wi["delta"])
        eps = fh - y
        hh_dot = nonsmooth.clip(hysteresis_rate(m.model, hh, v) - K[1] * eps, lim)
        fh_dot = nonsmooth.clip(force_rate(m.model, fh, u, v, m_hh, hh, dh) - K[0] * eps, lim)
        dh_dot = -K[2] * eps
        dz = (f_dot, h_dot, v, fh_dot, hh_dot, dh_dot, y - wi["f_ref"])
        return dz + ((x_dot,) if n_x else ()), _signals(z, v, h_dot, hh_dot, wi, aux)

    w0 = jax.tree.map(lambda a: a[0], w)
    z0 = tuple(carry.z[i] for i in range(7)) + ((carry.z[7:],) if n_x else ())
    z_new, out = rk_step(field, z0, settings.dt, w0, tableau(settings.method), hook)
    z_new = jnp.concatenate([jnp.stack(z_new[:7]), z_new[7]]) if n_x else jnp.stack(z_new)
    mem_new = jnp.stack([nonsmooth.clip(out["h_dot"], lim), out["h_hat_dot"]])
    return z_new, mem_new, out


def _sampled_step(m: LoopModel, carry: LoopCarry, w: dict, noise, settings: SimSettings,
                  held, hook):  # fmt: skip
    r"""SPEC §5's sampled loop: the controller at $t_k$ from the measurement and $v_{k-1}$, its
    $v_k$ held over ``substeps`` RK steps of plant and observer (module docstring)."""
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
    v = hook.control(v)

    def field(zs, wi):
        f, h, u, fh, hh, dh, ie = (zs[i] for i in range(7))
        ys = _sense(f, held, noise)
        h_dot, x_dot = _plant_h_rate(m.plant, h, u, v, zs[7:] if n_x else None)
        f_dot = force_rate(m.plant, f, u, v, h_dot, h, wi["delta"])
        eps = fh - ys
        hh_dot = hysteresis_rate(m.model, hh, v) - K[1] * eps
        fh_dot = force_rate(m.model, fh, u, v, hh_dot, hh, dh) - K[0] * eps
        dz = jnp.stack([f_dot, h_dot, jnp.broadcast_to(v, f.shape), fh_dot, hh_dot,
                        -K[2] * eps, ys - wi["f_ref"]])  # fmt: skip
        return (jnp.concatenate([dz, x_dot]) if n_x else dz), None

    tab = tableau(settings.method)

    def substep(zs, wj):
        return rk_step(field, zs, settings.dt, wj, tab, hook)[0], None

    z_new, _ = jax.lax.scan(substep, z, w)
    out = _signals(z, v, _plant_h_rate(m.plant, h, u, v, x)[0], hh_dot_est, wk, aux)
    mem_new = jnp.stack([v, jnp.zeros_like(v)])
    return z_new, mem_new, out


def plant_period(m: LoopModel, zp: tuple, v, delta, settings: SimSettings,
                 hook: Hooks = NO_HOOKS) -> tuple:  # fmt: skip
    r"""The true plant over one period $[t_k, t_k + T_s]$ with $v_k$ held, as the held
    measurement integrates it (SPEC §5): ``zp`` = ``(f, h, u)``, plus the plant's internal
    states (one array) for a plant with them, ``u`` [V] starting from the controller's $u_k$;
    ``v`` [V/s] = $v_k$; ``delta`` [mN/s] the disturbance at the period's stage times (shape
    ``(substeps, stages)``, ``stage_inputs(...)["delta"]`` of that step). ``settings.substeps``
    steps of ``settings.method``; returns ``zp`` at $t_k + T_s$. A controller outside JAX (the
    exported C, ``piezojax.export.sil``) closes the loop through it."""
    n_x = _n_internal(m.plant)

    def field(zs, wi):
        f, h, u = zs[:3]
        h_dot, x_dot = _plant_h_rate(m.plant, h, u, v, zs[3] if n_x else None)
        f_dot = force_rate(m.plant, f, u, v, h_dot, h, wi["delta"])
        return (f_dot, h_dot, v) + ((x_dot,) if n_x else ()), None

    tab = tableau(settings.method)

    def substep(zs, wj):
        return rk_step(field, zs, settings.dt, wj, tab, hook)[0], None

    zp_new, _ = jax.lax.scan(substep, tuple(zp), {"delta": delta})
    return zp_new


def _held_step(m: LoopModel, carry: LoopCarry, w: dict, noise, settings: SimSettings,
               held, hook):  # fmt: skip
    r"""SPEC §5's held measurement: the digital controller (``sim.digital.controller_update``)
    reads $y_k$ = the sensed $f(t_k)$ and $f^d(t_k)$, $f^{d\prime}(t_k)$ and advances its own
    states over the period; the plant ($f$, $h$, its internal states) is integrated with
    ``substeps`` RK steps with $v_k$ held, its voltage starting from the controller's $u_k$.

    The carry's $u$ is the controller's (the voltage it commands): the plant's $u(t)$ within the
    period is $u_k + (t - t_k) v_k$, which ends, to rounding, where the controller's does (the
    same steps of the same rate), and the next period starts from the controller's, so that the
    loop's controller is ``controller_step`` iterated on its own state, exactly."""
    check_digital(m.gains.kind, settings)
    z = carry.z
    n_x = _n_internal(m.plant)
    f, h, u = z[0], z[1], z[2]
    wk = jax.tree.map(lambda a: a[0, 0], w)
    y = _sense(f, held, noise)
    cs = ControllerState(u=u, f_hat=z[3], h_hat=z[4], delta_hat=z[5], int_e=z[6], v=carry.mem[0])
    cp = params_of(m.model, m.K, m.gains, settings)
    cs_new, v, law = controller_update(cp, cs, y, wk["f_ref"], wk["f_ref_rate"])
    v = hook.control(v)
    zp = (f, h, u) + ((z[7:],) if n_x else ())
    zp_new = plant_period(m, zp, v, w["delta"], settings, hook)
    cs_z = [cs_new.u, cs_new.f_hat, cs_new.h_hat, cs_new.delta_hat, cs_new.int_e]
    z_new = jnp.stack([zp_new[0], zp_new[1], *cs_z]).astype(z.dtype)
    if n_x:
        z_new = jnp.concatenate([z_new, zp_new[3]])
    x = z[7:] if n_x else None
    aux = {k: law[k] for k in ("sigma1_arg", "sigma1", "sigma2_arg", "sigma2")}
    out = _signals(z, v, _plant_h_rate(m.plant, h, u, v, x)[0], law["h_hat_dot"], wk, aux)
    mem_new = jnp.stack([v, jnp.zeros_like(v)])
    return z_new, mem_new, out


def step(
    model: LoopModel,
    carry: LoopCarry,
    inputs: dict,
    settings: SimSettings,
    hooks: Hooks = NO_HOOKS,
) -> tuple[LoopCarry, dict]:
    r"""Advance the loop by one sample period; return the new carry and the signals at its start.

    ``inputs`` holds the signals at the stage times of this step (``stage_inputs``) and the
    measurement ``noise`` [mN] added to f over the step, and optionally the sensor ``delay``
    (int32 scalar, in sample periods, 0 ≤ delay ≤ ``settings.max_delay``; default 0; clipped to
    that range under tracing). With ``max_delay > 0`` and delay d > 0 the observer and the
    controller see $y = f(t_n - dT) + \text{noise}$ held over the whole step (every RK stage
    and substep); d = 0 is the undelayed loop ($y = f$ + noise at every stage). After the step
    the buffer shifts in the true $f(t_n)$. A step whose new state is not finite is not taken:
    the state freezes and ``nonfinite_step`` records it. ``hooks`` (``sim.hooks``; static) are
    the identity by default; the scan driver passes the compiler's (``sim.run``).
    """
    hook = hooks.at(carry.n)
    noise = inputs["noise"]
    w = {k: v for k, v in inputs.items() if k not in ("noise", "delay")}
    delay = inputs.get("delay", jnp.zeros((), jnp.int32))
    held = _measurement(carry, delay, settings)
    if settings.mode == "paper":
        z_new, mem_new, out = _paper_step(model, carry, w, noise, settings, held, hook)
    elif settings.measurement == "held":
        z_new, mem_new, out = _held_step(model, carry, w, noise, settings, held, hook)
    else:
        z_new, mem_new, out = _sampled_step(model, carry, w, noise, settings, held, hook)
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
    return new, {k: out[k] for k in settings.signals}


def _shift(carry: LoopCarry, keep) -> Array:
    """The buffer after a step: the true f(t_n) in front, the oldest sample dropped."""
    if carry.ybuf.shape[0] == 0:
        return carry.ybuf
    new = jnp.concatenate([carry.z[:1], carry.ybuf[:-1]])
    return jnp.where(keep, new, carry.ybuf)
