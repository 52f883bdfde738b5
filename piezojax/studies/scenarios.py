r"""Random scenario families drawn from an explicit PRNG key (shared by sweep, attack and tuning).

A *scenario* is everything one closed-loop run is asked to face: the disturbance $\delta(t)$
[mN/s], the true plant's parameters (the model that observer and controller assume stays the
configuration's, SPEC §1 "Plant versus model"), the measurement noise on $f$ [mN], and the initial
state. A ``ScenarioDistribution`` (static, hashable: a ``jit`` static argument) describes how
scenarios are drawn; ``draw(key, distribution, base)`` draws one as a ``Draw`` pytree, and
``draw_batch(key, indices, ...)`` draws a batch that ``jax.vmap`` takes. Scenario ``i`` of a seed
is always drawn from ``jax.random.fold_in(PRNGKey(seed), i)``, so a scenario is reproducible from
its (seed, index) alone, whatever the batch, chunk or device it was drawn on.

Disturbance families (``DisturbanceFamily.kind``), all instances of one signal class,
``CompositeDisturbance``, so that a batch may mix families and still be one pytree:

``"fixed"``   the configuration's own ``[disturbance]`` (nothing drawn);
``"paper"``   the letter's $G[2\cos t + 1 + 2\Pi_{[t_1, t_1+w)} - 2\Pi_{[t_1+w, t_1+2w)}]$ with
              $G$, $t_1$, $w$ uniform in their ranges (letter: $G = 1$, $t_1 = 5.5$ s, $w = 1$ s);
``"sines"``   $\sum_k a_k \sin(\omega_k t + \phi_k)$, $a_k$ uniform, $\omega_k$ log-uniform,
              $\phi_k$ uniform on $[0, 2\pi)$;
``"pulses"``  random steps and pulses: start times uniform on $[0, t_\mathrm{end})$, amplitudes
              uniform, widths log-uniform, each a step (infinite width) with probability
              ``step_fraction``;
``"noise"``   band-limited Gaussian noise of standard deviation ``noise_std`` [mN/s] and flat
              spectrum on $(0, \omega_c]$: $\sum_k x_k \cos\omega_k t + y_k \sin\omega_k t$ at
              $\omega_k = k\,\omega_c/n$, $x_k, y_k \sim N(0, \sigma^2/n)$ (variance $\sigma^2$);
``"mixed"``   each scenario one of paper/sines/pulses/noise, chosen with ``weights``.

Every drawn disturbance is further multiplied by ``gain`` (a field of ``CompositeDisturbance``,
so that a sweep can set ``disturbance.gain``).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from piezojax._pytree import pytree_dataclass, replace, static_field
from piezojax.models.params import PHYSICAL_NAMES, PUBLISHED_FILE, TABLE_I, PlantParams
from piezojax.models.signals import (
    StepGrid,
    harmonic_rate,
    harmonic_sum,
    harmonic_tables,
    harmonics,
    harmonics_on_steps,
    measurement_noise,
)
from piezojax.sim.loop import LoopParams, Scenario
from piezojax.studies.fit_plants import draw_fitted_plant, is_classical, plant_dtype

FAMILIES = ("fixed", "paper", "sines", "pulses", "noise", "mixed")
MIXED_FAMILIES = ("paper", "sines", "pulses", "noise")

#: A width standing for "until the end of any horizon" (a step): finite, so no inf in gradients.
STEP_WIDTH = 1e9


# --------------------------------------------------------------------------------------------
# The disturbance signal every family draws


@pytree_dataclass
class CompositeDisturbance:
    r"""$\delta(t) = G\,[c\cos t + b + \sum_j A_j\,1\{s_j \le t < s_j + w_j\}
    + \sum_k a_k \sin(\omega_k t + \phi_k) + \sum_k x_k \cos\nu_k t + y_k \sin\nu_k t]$ [mN/s].

    ``gain`` $G$, ``cos_amp`` $c$, ``offset`` $b$; pulses ``pulse_start`` $s_j$ [s],
    ``pulse_width`` $w_j$ [s] (``STEP_WIDTH`` for a step), ``pulse_amp`` $A_j$; sines
    ``sine_amp`` $a_k$, ``sine_omega`` $\omega_k$ [rad/s], ``sine_phase`` $\phi_k$ [rad];
    noise harmonics ``noise_cos`` $x_k$, ``noise_sin`` $y_k$ at $\nu_k = k\,\nu_c/n$
    (``noise_omega()``), $n$ their number, $\nu_c$ the static ``noise_cutoff`` [rad/s]: the
    same frequencies for every scenario, so that a batch shares their tables.
    ``rate`` omits the pulses' impulses (as ``signals.PaperDisturbance``): it is not fed forward.
    The letter's disturbance is ``CompositeDisturbance.paper(G)`` (equal to
    ``signals.PaperDisturbance(G)`` on every t, tested).
    """

    gain: Array
    cos_amp: Array
    offset: Array
    pulse_start: Array
    pulse_width: Array
    pulse_amp: Array
    sine_amp: Array
    sine_omega: Array
    sine_phase: Array
    noise_cos: Array
    noise_sin: Array
    noise_cutoff: float = static_field(default=1.0)

    @classmethod
    def paper(cls, gain=1.0, start=5.5, width=1.0, n_pulses=0, n_sines=0, dtype=None):
        """The letter's disturbance, with ``n_pulses`` and ``n_sines`` zero slots (for mixing)."""
        a = lambda x: jnp.asarray(x, dtype=dtype)  # noqa: E731
        z = lambda n: jnp.zeros(n, dtype=dtype)  # noqa: E731
        start, width = a(start), a(width)
        return cls(
            gain=a(gain), cos_amp=a(2.0), offset=a(1.0),
            pulse_start=jnp.concatenate([jnp.stack([start, start + width]), z(n_pulses)]),
            pulse_width=jnp.concatenate([jnp.stack([width, width]), z(n_pulses)]),
            pulse_amp=jnp.concatenate([a([2.0, -2.0]), z(n_pulses)]),
            sine_amp=z(n_sines), sine_omega=z(n_sines), sine_phase=z(n_sines),
            noise_cos=z(0), noise_sin=z(0),
        )  # fmt: skip

    def noise_omega(self) -> Array:
        """The noise harmonics' frequencies [rad/s], of static data alone (``signals.harmonics``)."""
        return harmonics(self.noise_cos.shape[-1], self.noise_cutoff, self.noise_cos.dtype)

    def _groups(self) -> tuple:
        return ((self.sine_amp, self.sine_omega, self.sine_phase, None),
                (self.noise_sin, self.noise_omega(), None, self.noise_cos))  # fmt: skip

    def _terms(self, t: Array, harmonic: Array) -> Array:
        tp = t[..., None]
        inside = (tp >= self.pulse_start) & (tp < self.pulse_start + self.pulse_width)
        pulses = jnp.sum(jnp.where(inside, self.pulse_amp, 0.0), -1)
        return self.gain * (self.cos_amp * jnp.cos(t) + self.offset + pulses + harmonic)

    def value(self, t: ArrayLike) -> Array:
        t = jnp.asarray(t)
        return self._terms(t, sum(harmonic_sum(t, *g) for g in self._groups()))

    def grid_tables(self, period: float, offsets: np.ndarray, steps: int, dtype):
        """The phasor tables of the sines and the noise (``signals.harmonic_tables``)."""
        oms = [g[1] for g in self._groups()]
        return harmonic_tables(oms, period, offsets, steps, dtype)

    def value_on_steps(self, grid: StepGrid, tables=None) -> Array | None:
        r"""``value(grid.t)`` to rounding: the pulses and $c\cos t$ at ``grid.t`` itself (as
        ``value``: the pulse edges exactly where it puts them), the sines and the noise by angle
        addition (``signals.harmonics_on_steps``); ``None`` without sine or noise slots (nothing
        to gain: the loop evaluates ``value``)."""
        if self.sine_amp.size + self.noise_cos.size == 0:
            return None
        return self._terms(grid.t, harmonics_on_steps(grid, self._groups(), tables))

    def rate(self, t: ArrayLike) -> Array:
        t = jnp.asarray(t)
        harmonic = sum(harmonic_rate(t, *g) for g in self._groups())
        return self.gain * (-self.cos_amp * jnp.sin(t) + harmonic)


# --------------------------------------------------------------------------------------------
# The distribution (static description)


def _range(name: str, x, positive=False) -> tuple[float, float]:
    if isinstance(x, (int, float)) and not isinstance(x, bool):
        x = (x, x)
    try:
        lo, hi = (float(v) for v in x)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number or a [low, high] pair, got {x!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        raise ValueError(f"{name} must be a finite range with low <= high, got {x!r}")
    if positive and lo <= 0:
        raise ValueError(f"{name} must be > 0, got {x!r}")
    return lo, hi


@dataclasses.dataclass(frozen=True)
class DisturbanceFamily:
    """How disturbances are drawn (module docstring). Ranges are ``(low, high)`` pairs, uniform
    unless said otherwise; units mN/s for amplitudes, s for times, rad/s for frequencies."""

    kind: str = "fixed"
    gain: tuple[float, float] = (1.0, 1.0)
    pulse_time: tuple[float, float] = (5.5, 5.5)
    pulse_width: tuple[float, float] = (1.0, 1.0)
    n_sines: int = 8
    sine_amplitude: tuple[float, float] = (0.0, 1.0)
    sine_omega: tuple[float, float] = (0.1, 20.0)
    n_pulses: int = 4
    pulse_amplitude: tuple[float, float] = (-3.0, 3.0)
    random_pulse_width: tuple[float, float] = (0.05, 2.0)
    step_fraction: float = 0.3
    noise_std: float = 1.0
    noise_cutoff: float = 10.0
    n_noise: int = 32
    weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)

    def __post_init__(self):
        if self.kind not in FAMILIES:
            raise ValueError(f"disturbance family must be one of {FAMILIES}, got {self.kind!r}")
        for name in ("gain", "pulse_time", "pulse_amplitude", "sine_amplitude"):
            object.__setattr__(self, name, _range(name, getattr(self, name)))
        for name in ("pulse_width", "sine_omega", "random_pulse_width"):
            object.__setattr__(self, name, _range(name, getattr(self, name), positive=True))
        for name in ("n_sines", "n_pulses", "n_noise"):
            n = getattr(self, name)
            if isinstance(n, bool) or not isinstance(n, int) or n < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {n!r}")
        if not 0.0 <= self.step_fraction <= 1.0:
            raise ValueError(f"step_fraction must be in [0, 1], got {self.step_fraction!r}")
        if not (self.noise_std >= 0 and self.noise_cutoff > 0):
            raise ValueError("noise_std must be >= 0 and noise_cutoff > 0")
        w = tuple(float(x) for x in self.weights)
        if len(w) != len(MIXED_FAMILIES) or min(w) < 0 or sum(w) <= 0:
            raise ValueError(f"weights must be 4 numbers >= 0 (for {MIXED_FAMILIES}), got {w}")
        object.__setattr__(self, "weights", w)

    def slots(self) -> tuple[int, int, int]:
        """(number of random pulse slots, of sine slots, of noise harmonics) of the drawn
        signal; a mixed draw has all three (each masked by the family drawn)."""
        k = self.kind
        n_p = self.n_pulses if k in ("pulses", "mixed") else 0
        n_s = self.n_sines if k in ("sines", "mixed") else 0
        return n_p, n_s, self.n_noise if k in ("noise", "mixed") else 0


@dataclasses.dataclass(frozen=True)
class PlantUncertainty:
    r"""The true plant of each scenario: a Table I set chosen uniformly from ``sets`` (empty: the
    configuration's plant), then each parameter in ``names`` multiplied by $1 + r\,U(-1, 1)$,
    $r$ = ``relative`` (0.2 = ±20 %). ``model_follows_set``: the observer and controller assume
    the chosen set (the letter's Figure 7 way) instead of the configuration's model. Around a
    plant that is not the classical one (a fit's) the draws perturb that plant's own parameters
    (``studies.fit_plants``: ``names`` left at their default stand for all of them)."""

    relative: float = 0.0
    sets: tuple[int, ...] = ()
    source: str = "table"
    names: tuple[str, ...] = PHYSICAL_NAMES
    model_follows_set: bool = False

    def __post_init__(self):
        if not (math.isfinite(self.relative) and 0.0 <= self.relative < 1.0):
            raise ValueError(f"plant uncertainty must be in [0, 1), got {self.relative!r}")
        object.__setattr__(self, "sets", tuple(int(s) for s in self.sets))
        if any(s not in TABLE_I for s in self.sets):
            raise ValueError(f"plant sets must be among 1..4, got {self.sets}")
        if self.source not in ("table", "file"):
            raise ValueError(f"plant source must be 'table' or 'file', got {self.source!r}")
        object.__setattr__(self, "names", tuple(self.names))
        unknown = set(self.names) - set(PHYSICAL_NAMES)
        if unknown:
            raise ValueError(f"unknown plant parameters {sorted(unknown)}; know {PHYSICAL_NAMES}")


@dataclasses.dataclass(frozen=True)
class ScenarioDistribution:
    """A distribution of scenarios: disturbance family, plant uncertainty, measurement noise
    ``noise_std`` [mN] (white Gaussian, one value per sample held over the step), and the
    initial error ``initial_error`` as a fraction of $l$: a number $\\epsilon$ draws
    $e(0) \\sim U(-\\epsilon l, \\epsilon l)$, a pair $(a, b)$ draws $e(0) \\sim U(a l, b l)$
    ($-1 < a \\le b < 1$; stored as the pair), $f(0) = f^d(0) + e(0)$ (``None``: the
    configuration's initial state), and the sensor delay: an integer number of sample periods
    uniform on ``[0, delay_max]`` (0: none)."""

    disturbance: DisturbanceFamily = DisturbanceFamily()
    plant: PlantUncertainty = PlantUncertainty()
    noise_std: float = 0.0
    initial_error: float | tuple[float, float] | None = None
    delay_max: int = 0

    def __post_init__(self):
        d = self.delay_max
        if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or d < 0:
            raise ValueError(f"delay_max must be an integer >= 0 (sample periods), got {d!r}")
        object.__setattr__(self, "delay_max", int(d))
        if not (math.isfinite(self.noise_std) and self.noise_std >= 0):
            raise ValueError(f"measurement noise std must be >= 0, got {self.noise_std!r}")
        ie = self.initial_error
        if ie is not None:
            if isinstance(ie, (int, float)) and not isinstance(ie, bool):
                ie = (-float(ie), float(ie)) if ie >= 0 else (math.nan, math.nan)
            try:
                lo, hi = (float(x) for x in ie)
            except (TypeError, ValueError):
                lo = hi = math.nan
            if not -1.0 < lo <= hi < 1.0:
                raise ValueError(
                    "initial error must be a fraction of l in [0, 1) or a pair -1 < low <= high "
                    f"< 1, got {self.initial_error!r} (the barrier guarantee needs e(0) inside "
                    "(-l, l), Assumption 4)"
                )
            object.__setattr__(self, "initial_error", (lo, hi))

    def max_initial_error(self) -> float | None:
        """$\\sup |e(0)|/l$ over the distribution (``None``: the configuration's initial state)."""
        if self.initial_error is None:
            return None
        return max(abs(x) for x in self.initial_error)


# --------------------------------------------------------------------------------------------
# Drawing


@pytree_dataclass
class Draw:
    """One drawn scenario: the loop's parameters (true plant drawn, model as configured), the
    scenario (disturbance, initial state), measurement-noise std [mN], the noise key and the
    sensor delay [sample periods] (int32; the ``delay`` argument of ``simulate``)."""

    params: LoopParams
    scenario: Scenario
    noise_std: Array
    noise_key: Array
    delay: Array


def _scale(u, lo_hi):
    lo, hi = lo_hi
    return lo + u * (hi - lo)


def _log_scale(u, lo_hi):
    lo, hi = lo_hi
    return jnp.exp(math.log(lo) + u * (math.log(hi) - math.log(lo)))


def draw_disturbance(
    key: Array, fam: DisturbanceFamily, t_end: float, dtype=None
) -> CompositeDisturbance:
    """One disturbance of family ``fam`` (not ``"fixed"``) on the horizon ``[0, t_end]`` [s].

    All uniform variates come from one ``uniform(key_u, (n,))`` call and all normal ones from
    one ``normal(key_n, ...)`` call (one random-bits kernel each: small programs, fast compiles).
    """
    n_p, n_sin, n_noi = fam.slots()
    k_u, k_n = jax.random.split(key)
    u = jax.random.uniform(k_u, (4 + 4 * n_p + 3 * n_sin,), dtype)
    pos = [0]

    def nxt(m=None):  # the next variate (m=None) or the next m of them, in a fixed order
        i = pos[0]
        pos[0] += 1 if m is None else m
        return u[i] if m is None else u[i : i + m]

    zero = jnp.zeros((), dtype)
    gain = _scale(nxt(), fam.gain)
    # paper: G [2 cos t + 1 + pulses], the second pulse right after the first
    t1, w1 = _scale(nxt(), fam.pulse_time), _scale(nxt(), fam.pulse_width)
    paper = CompositeDisturbance.paper(1.0, t1, w1, dtype=dtype)
    u_which = nxt()
    # random steps and pulses
    ps = _scale(nxt(n_p), (0.0, t_end))
    is_step = nxt(n_p) < fam.step_fraction
    pw = jnp.where(
        is_step, jnp.asarray(STEP_WIDTH, dtype), _log_scale(nxt(n_p), fam.random_pulse_width)
    )
    pa = _scale(nxt(n_p), fam.pulse_amplitude)
    # random sines, then band-limited noise (x cos + y sin at the static harmonics)
    sa = _scale(nxt(n_sin), fam.sine_amplitude)
    so = _log_scale(nxt(n_sin), fam.sine_omega)
    sp = _scale(nxt(n_sin), (0.0, 2 * math.pi))
    xy = jax.random.normal(k_n, (2, n_noi), dtype) * (fam.noise_std / math.sqrt(max(n_noi, 1)))

    if fam.kind == "mixed":
        cum = np.cumsum(fam.weights) / np.sum(fam.weights)
        which = jnp.sum(u_which >= jnp.asarray(cum[:-1], dtype))
    else:
        which = jnp.asarray(MIXED_FAMILIES.index(fam.kind))
    is_paper, is_sines, is_pulses, is_noise = (which == i for i in range(4))
    pulse_mask = jnp.concatenate([jnp.full(2, is_paper), jnp.full(n_p, is_pulses)])

    return CompositeDisturbance(
        gain=gain,
        cos_amp=jnp.where(is_paper, paper.cos_amp, zero),
        offset=jnp.where(is_paper, paper.offset, zero),
        pulse_start=jnp.concatenate([paper.pulse_start, ps]),
        pulse_width=jnp.concatenate([paper.pulse_width, pw]),
        pulse_amp=jnp.where(pulse_mask, jnp.concatenate([paper.pulse_amp, pa]), zero),
        sine_amp=jnp.where(is_sines, sa, zero), sine_omega=so, sine_phase=sp,
        noise_cos=jnp.where(is_noise, xy[0], zero), noise_sin=jnp.where(is_noise, xy[1], zero),
        noise_cutoff=float(fam.noise_cutoff),
    )  # fmt: skip


def _set_table(sets, source, dtype) -> Array:
    table = {"table": TABLE_I, "file": PUBLISHED_FILE}[source]
    return jnp.asarray([[table[s][n] for n in PHYSICAL_NAMES] for s in sets], dtype=dtype)


def plant_from_vector(x: Array) -> PlantParams:
    """``PlantParams`` from a vector in ``PHYSICAL_NAMES`` order."""
    return PlantParams(**{n: x[i] for i, n in enumerate(PHYSICAL_NAMES)})


def plant_vector(P: PlantParams) -> Array:
    """The parameters of ``P`` as a vector in ``PHYSICAL_NAMES`` order."""
    return jnp.stack([jnp.asarray(getattr(P, n)) for n in PHYSICAL_NAMES])


def draw_plant(key: Array, unc: PlantUncertainty, base: PlantParams) -> tuple[PlantParams, Array]:
    """The true plant (set choice, then ±``relative`` uniform factors) and the set's nominal
    values (for ``model_follows_set``), both as ``PlantParams``/vector. Around any other plant
    (a fit's): ``fit_plants.draw_fitted_plant`` and no nominal (``None``)."""
    if not (is_classical(base) and isinstance(unc, PlantUncertainty)):
        return draw_fitted_plant(key, unc, base), None
    dtype = jnp.result_type(base.A)
    u = jax.random.uniform(key, (len(PHYSICAL_NAMES) + 1,), dtype)
    if unc.sets:
        table = _set_table(unc.sets, unc.source, dtype)
        which = jnp.minimum((u[-1] * len(unc.sets)).astype(jnp.int32), len(unc.sets) - 1)
        nominal = table[which]
    else:
        nominal = plant_vector(base).astype(dtype)
    mask = jnp.asarray([n in unc.names for n in PHYSICAL_NAMES])
    factor = 1.0 + unc.relative * (2.0 * u[:-1] - 1.0)
    return plant_from_vector(jnp.where(mask, nominal * factor, nominal)), nominal


#: ``fold_in`` tag of the sensor-delay stream of a draw's key.
DELAY_STREAM = 0x5E1A


def draw(key: Array, dist: ScenarioDistribution, params: LoopParams, scenario: Scenario,
         t_end: float) -> Draw:  # fmt: skip
    """Draw one scenario around the configuration's ``params`` and ``scenario``.

    Keys: ``split(key, 4)`` → disturbance, plant, initial error, measurement noise; the sensor
    delay (``delay_max > 0`` only) from ``fold_in(key, DELAY_STREAM)``, so that the other draws
    are unchanged by it. Pure and traceable (vmap it, or use ``draw_batch``).
    """
    dtype = plant_dtype(params.plant)
    k_d, k_p, k_e, k_n = jax.random.split(key, 4)
    if dist.disturbance.kind == "fixed":
        disturbance = scenario.disturbance
    else:
        disturbance = draw_disturbance(k_d, dist.disturbance, t_end, dtype)
    plant, nominal = draw_plant(k_p, dist.plant, params.plant)
    model = plant_from_vector(nominal) if dist.plant.model_follows_set else params.model
    new_params = replace(params, plant=plant, model=model)
    f0 = scenario.f0
    if dist.initial_error is not None:
        l = params.controller.l
        lo, hi = dist.initial_error
        r = jax.random.uniform(k_e, (), dtype, -1.0, 1.0)
        # symmetric: hi * l * r exactly (the draws of the one-number form)
        e0 = l * (hi * r if lo == -hi else lo + 0.5 * (hi - lo) * (r + 1.0))
        f0 = (scenario.reference.value(jnp.zeros((), dtype)) + e0).astype(dtype)
    new_scenario = replace(scenario, disturbance=disturbance, f0=f0)
    if dist.delay_max > 0:
        k_delay = jax.random.fold_in(key, DELAY_STREAM)
        delay = jax.random.randint(k_delay, (), 0, dist.delay_max + 1, jnp.int32)
    else:
        delay = jnp.zeros((), jnp.int32)
    return Draw(new_params, new_scenario, jnp.asarray(dist.noise_std, dtype), k_n, delay)


def scenario_key(seed: int | Array, index: ArrayLike) -> Array:
    """The key of scenario ``index`` of ``seed``: ``fold_in(PRNGKey(seed), index)``."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), index)


def draw_batch(seed: int, indices: ArrayLike, dist: ScenarioDistribution, params: LoopParams,
               scenario: Scenario, t_end: float) -> Draw:  # fmt: skip
    """Scenarios ``indices`` of ``seed`` as one batched ``Draw`` (leading axis = batch); jitted
    (``dist`` and ``t_end`` static)."""
    return draw_keyed(jax.random.PRNGKey(seed), indices, dist, params, scenario, t_end)


def draw_keyed(key: Array, indices: ArrayLike, dist: ScenarioDistribution, params: LoopParams,
               scenario: Scenario, t_end: float) -> Draw:  # fmt: skip
    """Scenarios ``indices`` drawn from ``fold_in(key, i)`` as one batched ``Draw``
    (``draw_batch`` with ``key = PRNGKey(seed)``; a derived key names another stream)."""
    return _draw_keyed(key, jnp.asarray(indices), dist, params, scenario, t_end)


@jax.jit(static_argnames=("dist", "t_end"))
def _draw_keyed(key, indices, dist, params, scenario, t_end):
    return jax.vmap(lambda i: draw(jax.random.fold_in(key, i), dist, params, scenario, t_end))(
        indices
    )


def draw_bytes(dist: ScenarioDistribution, params: LoopParams, scenario: Scenario,
               t_end: float) -> int:  # fmt: skip
    """The memory [bytes] of one drawn scenario (every leaf of its ``Draw``), from the shapes
    alone (``jax.eval_shape``: nothing is drawn)."""
    shapes = jax.eval_shape(lambda: draw(jax.random.PRNGKey(0), dist, params, scenario, t_end))
    return int(sum(np.prod(x.shape, dtype=np.int64) * np.dtype(x.dtype).itemsize
                   for x in jax.tree.leaves(shapes)))  # fmt: skip


def noise_sequence(d: Draw, n_samples: int) -> Array:
    """The whole noise sequence of a draw, shape ``(n_samples,)``: the ``noise`` argument of
    ``simulate`` that reproduces what the sweep engine computed online."""
    dtype = plant_dtype(d.params.plant)
    ns = jnp.arange(n_samples)
    return jax.vmap(lambda n: measurement_noise(d.noise_key, d.noise_std, n, dtype))(ns)


def index_draw(batch: Draw, i: int) -> Draw:
    """Scenario ``i`` of a batched ``Draw``."""
    return jax.tree.map(lambda a: a[i], batch)


def as_numpy(tree):
    """A pytree's leaves as NumPy arrays (for files and reports)."""
    return jax.tree.map(np.asarray, tree)
