r"""References and disturbances: pure functions of time with pytree parameters (SPEC §4).

Every signal has ``value(t)`` and ``rate(t)`` (its time derivative, the feed-forward $f^{d\prime}$
for a reference). All parameters are array leaves, so a batch of signals of the same kind can be
``vmap``-ed over and differentiated through. Units follow the quantity: mN for references and
disturbances (a disturbance is in mN/s: it enters $f'$ directly), s for times, rad/s for
frequencies.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from piezojax._pytree import pytree_dataclass


def _f(x, dtype=None):
    return jnp.asarray(x, dtype=dtype)


@pytree_dataclass
class Squdel:
    r"""The letter's smooth square wave: $f^d(t) = a\cos(\omega t)/\sqrt{\kappa^2 \sin^2(\omega t)
    + \cos^2(\omega t)} + b$, with $f^{d\prime} = -a\kappa^2\omega\sin(\omega t)/(\cos^2(\omega t)
    + \kappa^2 \sin^2(\omega t))^{3/2}$. Paper: $\omega = 1$ rad/s, $\kappa = 0.09$, $a = b = 1$."""

    omega: Array
    kappa: Array
    amplitude: Array
    offset: Array

    @classmethod
    def create(cls, omega=1.0, kappa=0.09, amplitude=1.0, offset=1.0, dtype=None):
        return cls(_f(omega, dtype), _f(kappa, dtype), _f(amplitude, dtype), _f(offset, dtype))

    def value(self, t: ArrayLike) -> Array:
        s, c = jnp.sin(self.omega * t), jnp.cos(self.omega * t)
        return self.amplitude * c / jnp.sqrt(self.kappa**2 * s * s + c * c) + self.offset

    def rate(self, t: ArrayLike) -> Array:
        s, c = jnp.sin(self.omega * t), jnp.cos(self.omega * t)
        d = c * c + self.kappa**2 * s * s
        return -self.amplitude * self.kappa**2 * self.omega * s / (d * jnp.sqrt(d))


@pytree_dataclass
class Constant:
    """A constant signal."""

    level: Array

    @classmethod
    def create(cls, level=0.0, dtype=None):
        return cls(_f(level, dtype))

    def value(self, t: ArrayLike) -> Array:
        return self.level + jnp.zeros_like(jnp.asarray(t, dtype=self.level.dtype))

    def rate(self, t: ArrayLike) -> Array:
        return jnp.zeros_like(self.value(t))


@pytree_dataclass
class Step:
    """``initial`` before ``time``, ``final`` from ``time`` on. Its rate is taken as 0 (the impulse
    at the jump is not fed forward)."""

    time: Array
    initial: Array
    final: Array

    @classmethod
    def create(cls, time=1.0, initial=0.0, final=1.0, dtype=None):
        return cls(_f(time, dtype), _f(initial, dtype), _f(final, dtype))

    def value(self, t: ArrayLike) -> Array:
        return jnp.where(t >= self.time, self.final, self.initial)

    def rate(self, t: ArrayLike) -> Array:
        return jnp.zeros_like(self.value(t))


@pytree_dataclass
class SumOfSines:
    r"""$b + \sum_i a_i \sin(\omega_i t + \phi_i)$, with arrays ``amplitudes``, ``omegas``
    [rad/s], ``phases`` [rad] of equal length."""

    offset: Array
    amplitudes: Array
    omegas: Array
    phases: Array

    @classmethod
    def create(cls, amplitudes, omegas, phases=None, offset=0.0, dtype=None):
        amplitudes = jnp.atleast_1d(_f(amplitudes, dtype))
        omegas = jnp.atleast_1d(_f(omegas, dtype))
        phases = jnp.zeros_like(amplitudes) if phases is None else jnp.atleast_1d(_f(phases, dtype))
        if not (amplitudes.shape == omegas.shape == phases.shape):
            raise ValueError("SumOfSines: amplitudes, omegas and phases must have equal length")
        return cls(_f(offset, dtype), amplitudes, omegas, phases)

    def value(self, t: ArrayLike) -> Array:
        t = jnp.asarray(t)[..., None]
        return self.offset + jnp.sum(self.amplitudes * jnp.sin(self.omegas * t + self.phases), -1)

    def rate(self, t: ArrayLike) -> Array:
        t = jnp.asarray(t)[..., None]
        w = self.amplitudes * self.omegas
        return jnp.sum(w * jnp.cos(self.omegas * t + self.phases), -1)

    def grid_tables(self, period: float, offsets: np.ndarray, steps: int, dtype) -> SinesTables:
        """``sines_tables`` of the frequencies (``signals.grid_tables``)."""
        return sines_tables(self.omegas, period, offsets, steps, dtype)

    def value_on_steps(self, grid: StepGrid, tables: SinesTables | None = None) -> Array:
        """``value(grid.t)`` to rounding, by angle addition (``sines_on_steps``)."""
        sines = sines_on_steps(grid, self.amplitudes, self.omegas, self.phases, tables=tables)
        return (self.offset + sines).astype(grid.t.dtype)


def unit_pulse(x: ArrayLike) -> Array:
    r"""The unit rectangle $\Pi(x) = 1$ on $[-1/2, 1/2)$, else 0."""
    return jnp.where((x >= -0.5) & (x < 0.5), 1.0, 0.0)


@pytree_dataclass
class PaperDisturbance:
    r"""The letter's disturbance $\delta(t) = G\,[2\cos t + 1 + 2\Pi(t - 6) - 2\Pi(t - 7)]$ (SPEC §4):
    $+2G$ on $[5.5, 6.5)$ and $-2G$ on $[6.5, 7.5)$ on top of $G(2\cos t + 1)$. $G$ = ``gain``."""

    gain: Array

    @classmethod
    def create(cls, gain=1.0, dtype=None):
        return cls(_f(gain, dtype))

    def value(self, t: ArrayLike) -> Array:
        t = jnp.asarray(t)
        pulses = 2.0 * unit_pulse(t - 6.0) - 2.0 * unit_pulse(t - 7.0)
        return self.gain * (2.0 * jnp.cos(t) + 1.0 + pulses.astype(t.dtype))

    def rate(self, t: ArrayLike) -> Array:
        return -2.0 * self.gain * jnp.sin(jnp.asarray(t))


@pytree_dataclass
class SignalSum:
    """The sum of several signals (a tuple of any of the above)."""

    terms: tuple

    def value(self, t: ArrayLike) -> Array:
        return sum(s.value(t) for s in self.terms)

    def rate(self, t: ArrayLike) -> Array:
        return sum(s.rate(t) for s in self.terms)


# --------------------------------------------------------------------------------------------
# Signals on the stage grid of consecutive steps (what the loop hoists, SPEC §4-5)

#: The fewest consecutive steps for which ``values_on_steps`` uses a signal's ``value_on_steps``
#: (below it, the per-call tables cost about what the direct evaluation does).
MIN_GRID_STEPS = 8
#: Steps per row of ``sines_on_steps``: one phasor table of this many steps serves every row.
GRID_ROW = 128


@dataclasses.dataclass(frozen=True)
class StepGrid:
    r"""The stage times of consecutive steps $n_0, n_0 + 1, \ldots$: ``t`` [s], shape
    ``(S,) + offsets.shape``, is $(n_0 + m)\,T + o\,T$ as the loop computes it, ``n0`` the
    first step's index (an integer scalar, may be traced), ``period`` $T$ [s] and ``offsets``
    $o$ the stage offsets in units of $T$ (static NumPy, each $\ge 0$; 1 is the next step's
    start)."""

    t: Array
    n0: Array
    period: float
    offsets: np.ndarray


def grid_tables(signal, period: float, offsets: np.ndarray, steps: int, dtype):
    """The tables that ``signal.value_on_steps`` needs for blocks of ``steps`` consecutive steps
    (of ``period`` and stage ``offsets``, as ``StepGrid``) and that depend on the signal alone:
    computed once, they serve every block (``values_on_steps(..., tables=...)``). ``None``
    where the signal has no such form (then ``values_on_steps`` evaluates ``value(t)``)."""
    make = getattr(signal, "grid_tables", None)
    if make is None or steps < MIN_GRID_STEPS:
        return None
    return make(float(period), np.asarray(offsets, dtype=np.float64), int(steps), dtype)


def values_on_steps(signal, t: Array, n: Array, period: float, offsets: np.ndarray,
                    tables=None) -> Array:  # fmt: skip
    """``signal.value(t)`` (in ``t``'s dtype) at the stage times ``t`` of the steps ``n``
    (``StepGrid``): through the signal's ``value_on_steps(grid, tables)`` where it has one
    (it may return ``None``: no faster form) and ``n`` is a vector of at least
    ``MIN_GRID_STEPS`` consecutive steps, else ``value(t)`` itself. Both agree to rounding
    (tests/test_stage_signals). Without ``tables`` the steps are checked to be consecutive
    under tracing (``lax.cond``); ``tables`` (``grid_tables`` for ``len(n)`` steps) promise
    it: the caller made ``n`` consecutive."""
    n = jnp.asarray(n)
    on_steps = getattr(signal, "value_on_steps", None)

    def direct():
        return jnp.asarray(signal.value(t)).astype(t.dtype)

    if on_steps is None or n.ndim != 1 or n.shape[0] < MIN_GRID_STEPS:
        return direct()
    grid = StepGrid(t, n[0], float(period), np.asarray(offsets, dtype=np.float64))
    fast = on_steps(grid, tables)
    if fast is None:
        return direct()
    fast = fast.astype(t.dtype)
    if tables is not None:
        return fast
    consecutive = jnp.all(n == n[0] + jnp.arange(n.shape[0], dtype=n.dtype))
    # The grid's values are computed outside the cond (inside a branch XLA:CPU runs them
    # several times slower); the direct form only runs where the steps are not consecutive.
    return jax.lax.cond(consecutive, lambda x: x, lambda x: direct(), fast)


def _phasor(angle):
    return jnp.cos(angle), jnp.sin(angle)


def _layout(offsets: np.ndarray, steps: int):
    """The static layout of ``sines_on_steps``: each offset's whole steps and column (its
    distinct fraction of a step), the columns, the row length M and the number of rows R."""
    o = np.asarray(offsets, dtype=np.float64).reshape(-1)
    whole = np.floor(o)  # an offset o = whole steps + a fraction of one
    cols, col_of = np.unique(o - whole, return_inverse=True)
    n_points = steps + int(whole.max())
    M = min(n_points, GRID_ROW)
    return whole.astype(np.int64), cols, col_of, M, -(-n_points // M)


@pytree_dataclass
class SinesTables:
    r"""The tables of ``sines_on_steps`` that depend on the frequencies alone (``sines_tables``):
    ``d`` the in-row phasors $[\sin, \cos](\omega_k m T)$, shape ``(M, 2K)``, and ``e`` the
    stage phasors $[\cos, \sin](\omega_k f T)$ of the offsets' distinct fractions $f$ of a
    step, shape ``(2, F, K)``."""

    d: Array
    e: Array


def sines_tables(omegas, period: float, offsets: np.ndarray, steps: int, dtype) -> SinesTables:
    """The phasor tables of ``sines_on_steps`` for ``steps`` consecutive steps of ``period``
    [s] and stage ``offsets`` (``StepGrid``), frequencies ``omegas`` [rad/s]."""
    om = jnp.asarray(omegas, dtype)
    _, cols, _, M, _ = _layout(offsets, steps)
    T = float(period)
    ec, es = _phasor(om * jnp.asarray(cols * T, dtype)[:, None])  # (F, K)
    L = math.isqrt(M - 1) + 1  # in-row step m = q L + l
    lc, ls = _phasor(om * jnp.asarray(np.arange(L) * T, dtype)[:, None])
    qc, qs = _phasor(om * jnp.asarray(np.arange(-(-M // L)) * (L * T), dtype)[:, None])
    dc = (qc[:, None] * lc - qs[:, None] * ls).reshape(-1, om.shape[-1])[:M]  # (M, K)
    ds = (qs[:, None] * lc + qc[:, None] * ls).reshape(-1, om.shape[-1])[:M]
    return SinesTables(jnp.concatenate([ds, dc], -1), jnp.stack([ec, es]))


def sines_on_steps(grid: StepGrid, amplitudes, omegas, phases, cos_amplitudes=None,
                   tables: SinesTables | None = None) -> Array:  # fmt: skip
    r"""$\sum_k a_k \sin(\omega_k t + \phi_k)\ [+\ b_k \cos(\omega_k t + \phi_k)]$ at the
    stage times of ``grid``, shape ``grid.t.shape``, by angle addition (SPEC §4's signals,
    evaluated as the loop hoists them).

    Each slot is $\mathrm{Im}(c_k e^{i\theta})$, $c_k = a_k + i b_k$. The steps are cut into
    rows of ``GRID_ROW``; at a row's start time $t_r$ the phasor $e^{i(\omega t_r + \phi)}$ is
    evaluated once per slot, the in-row phasors $e^{i\omega m T}$ (a two-level table) and the
    stage phasors $e^{i\omega o T}$ (one per distinct offset within a step; an offset of 1 is
    the next step's 0) once per call, and the sum over slots of every (step, offset) is a
    matrix product. ``tables`` (``sines_tables`` of these ``omegas`` for as many steps): the
    in-row and stage phasors made once per signal instead of per call. ``phases=None``
    (zero): the phasors of every stage time are made of the frequencies alone and the sum is
    one product with the $c_k$ (``_shared_on_steps``: shared by a batch of shared
    frequencies). The error is a few rounding units of $\sum_k |c_k|$
    on top of the direct form's own, $\varepsilon\,|\omega t + \phi|$ from rounding the
    angle.
    """
    dtype = grid.t.dtype
    S = grid.t.shape[0]
    a = jnp.asarray(amplitudes, dtype)
    om = jnp.asarray(omegas, dtype)
    ph = None if phases is None else jnp.asarray(phases, dtype)
    b = None if cos_amplitudes is None else jnp.asarray(cos_amplitudes, dtype)
    if a.shape[-1] == 0:
        return jnp.zeros(grid.t.shape, dtype)
    k, cols, col_of, M, R = _layout(grid.offsets, S)
    T = grid.period
    if tables is None:
        tables = sines_tables(om, T, grid.offsets, S, dtype)
    elif tables.d.shape != (M, 2 * om.shape[-1]):
        raise ValueError(f"sines_on_steps: tables of {tables.d.shape[0]} in-row steps and "
                         f"{tables.d.shape[1] // 2} slots for {M} and {om.shape[-1]}; make them "
                         f"with sines_tables for {S} steps")  # fmt: skip
    # the row start phasors from their angles (per slot: the last axis)
    t_row = (grid.n0 + jnp.arange(R) * M).astype(dtype) * jnp.asarray(T, dtype)
    angle = om * t_row[:, None]
    cr, sr = _phasor(angle if ph is None else angle + ph)  # (R, K)
    ec, es = tables.e[0], tables.e[1]
    if ph is None:  # the grid's phasors are of the frequencies alone: one product with c
        return _shared_on_steps(grid, a, b, cr, sr, tables, k, col_of, M, R)
    # G = c e^{i theta_r}, W = G e^{i omega o T}: (R, F, K)
    gr = a * cr if b is None else a * cr - b * sr
    gi = a * sr if b is None else a * sr + b * cr
    wr = gr[:, None] * ec - gi[:, None] * es
    wi = gr[:, None] * es + gi[:, None] * ec
    # Im(W D) summed over the slots, for every row, in-row step and offset: (R, M, F)
    w_cat = jnp.concatenate([wr, wi], -1)
    hi = jax.lax.Precision.HIGHEST
    out = jnp.einsum("mj,nj->mn", tables.d, w_cat.reshape(R * cols.size, -1), precision=hi)
    out = out.reshape(M, R, cols.size).transpose(1, 0, 2).reshape(R * M, cols.size)
    # every stage as a slice of the table (static): steps k .. k + S of its offset's column
    return jnp.stack([out[k[i] : k[i] + S, col_of[i]] for i in range(k.size)], -1).reshape(
        grid.t.shape
    )


def _shared_on_steps(grid, a, b, cr, sr, tables, k, col_of, M, R) -> Array:
    r"""``sines_on_steps`` without phases: the phasors $e^{i\omega_k t}$ of every stage time
    (row × in-row × stage phasor), then $\mathrm{Im}$ of their sum weighted by $c_k$, one
    matrix-vector product. The phasors depend on the frequencies and the steps alone: where
    those are shared by a batch (``harmonics``), ``vmap`` makes them once and the products of
    the batch one matrix product."""
    K = a.shape[-1]
    ds, dc = tables.d[:, :K], tables.d[:, K:]
    ec, es = tables.e[0], tables.e[1]
    # e^{i omega (t_r + m T)}: (R, M, K), then times e^{i omega f T}: (R M, F, K)
    pr = cr[:, None] * dc - sr[:, None] * ds
    pi = sr[:, None] * dc + cr[:, None] * ds
    qr = (pr[:, :, None] * ec - pi[:, :, None] * es).reshape(R * M, -1, K)
    qi = (pr[:, :, None] * es + pi[:, :, None] * ec).reshape(R * M, -1, K)
    S = grid.t.shape[0]
    # every stage's phasors as a slice of the table (static): (S, stages, 2K)
    q = jnp.stack([jnp.concatenate([qi[k[i] : k[i] + S, col_of[i]], qr[k[i] : k[i] + S, col_of[i]]],
                                   -1) for i in range(k.size)], 1)  # fmt: skip
    coef = jnp.concatenate([a, jnp.zeros_like(a) if b is None else b], -1)
    hi = jax.lax.Precision.HIGHEST
    return jnp.einsum("spj,j->sp", q, coef, precision=hi).reshape(grid.t.shape)


def harmonics(n: int, cutoff: float, dtype=None) -> Array:
    r"""The $n$ harmonics $\omega_k = k\,\omega_c/n$, $k = 1..n$, of a band up to ``cutoff``
    $\omega_c$ [rad/s] (band-limited noise, SPEC §4): static data alone, so that a batch shares
    them (and their ``sines_tables``)."""
    return jnp.arange(1, n + 1, dtype=dtype) * (float(cutoff) / max(n, 1))


def harmonic_sum(t, amplitudes, omegas, phases=None, cos_amplitudes=None) -> Array:
    r"""$\sum_k a_k \sin\theta_k + b_k \cos\theta_k$, $\theta_k = \omega_k t + \phi_k$, at
    ``t`` (any shape; the slots on the last axis of the others), directly."""
    theta = omegas * jnp.asarray(t)[..., None]
    theta = theta if phases is None else theta + phases
    terms = amplitudes * jnp.sin(theta)
    terms = terms if cos_amplitudes is None else terms + cos_amplitudes * jnp.cos(theta)
    return jnp.sum(terms, -1)


def harmonic_rate(t, amplitudes, omegas, phases=None, cos_amplitudes=None) -> Array:
    """The time derivative of ``harmonic_sum``."""
    theta = omegas * jnp.asarray(t)[..., None]
    theta = theta if phases is None else theta + phases
    terms = (amplitudes * omegas) * jnp.cos(theta)
    if cos_amplitudes is not None:
        terms = terms - (cos_amplitudes * omegas) * jnp.sin(theta)
    return jnp.sum(terms, -1)


def harmonic_tables(omegas: list, period: float, offsets: np.ndarray, steps: int, dtype):
    """``sines_tables`` of each group of frequencies in ``omegas`` (``None`` for an empty one),
    as a tuple; ``None`` if every group is empty (``harmonics_on_steps``'s ``tables``)."""
    tabs = tuple(sines_tables(om, period, offsets, steps, dtype) if om.shape[-1] else None
                 for om in omegas)  # fmt: skip
    return None if all(x is None for x in tabs) else tabs


def harmonics_on_steps(grid: StepGrid, groups, tables=None) -> Array:
    """The sum of ``sines_on_steps`` of each group ``(amplitudes, omegas, phases,
    cos_amplitudes)`` (phases or cos_amplitudes ``None``: zero), with ``tables`` from
    ``harmonic_tables`` of the groups' frequencies (or ``None``). Frequencies made of static
    data (``harmonics``) leave their tables unbatched under ``vmap``: one product for all."""
    tables = (None,) * len(groups) if tables is None else tables
    return sum(sines_on_steps(grid, a, om, ph, b, tables=tab)
               for (a, om, ph, b), tab in zip(groups, tables, strict=True))  # fmt: skip


SIGNAL_KINDS = {
    "squdel": Squdel,
    "constant": Constant,
    "step": Step,
    "sines": SumOfSines,
    "paper": PaperDisturbance,
}


def measurement_noise(noise_key: Array, std: ArrayLike, n: ArrayLike, dtype=None) -> Array:
    """The noise [mN] of sample ``n`` (held over step n): ``std * N(0, 1)`` from
    ``fold_in(noise_key, n)``, independent of how the horizon is split into blocks or chunks."""
    return std * jax.random.normal(jax.random.fold_in(noise_key, n), (), dtype)
