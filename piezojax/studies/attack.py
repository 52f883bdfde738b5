r"""Worst-case disturbance search: gradient ascent through the closed loop on a bounded $\delta(t)$.

With plant, observer and controller fixed, the attacker chooses $\delta(t)$ (mN/s, it enters
$f'$ directly, SPEC §1) as a piecewise-linear spline on knots $t_j = j\,\Delta$ (``spacing``),
under two bounds: $\max|\delta| \le D$ and $\max|\delta'| \le R$. For a piecewise-linear
spline both maxima are attained at (or between) knots, so the bounds are exact:
$\max|\delta| = \max_j|c_j|$, $\max|\delta'| = \max_j|c_{j+1} - c_j|/\Delta$.

Feasibility by construction: the attacker's free parameters are raw knots $\rho$; the
disturbance is $c = \rho\,\min(D/\max|\rho|, R\Delta/\max|\Delta\rho|)$, which always touches
at least one bound (a larger disturbance is the stronger one; its shape is what is searched).

Objective (ascended): the smooth maximum $\frac1\beta \log\sum_n \exp(\beta\min(|e_n|/l, 1.5))$
(``sim.run.online_metrics``' ``soft_max_ratio``, capped so that it stays bounded once the barrier
is broken), by Adam from ``starts`` random starts ``vmap``-ed together. The barrier is *broken*
when the exact $\max_n |e_n|/l \ge 1$ for some start at some iterate (or a run diverges).

``bisect`` finds the smallest bound $D$ (with $R = $ ``rate_per_bound`` $\cdot D$) at which the
attack breaks the barrier, and ``random_search`` does the same with the best of $N$ random
disturbances per bound from the attack's own start distribution, $N$ = the number of closed-loop
simulations the attack is allowed per bound (``starts × iterations``; each gradient evaluation is
counted as one simulation, although it costs several forward runs).
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from piezojax import limits
from piezojax._pytree import pytree_dataclass, replace
from piezojax.gradients.strategy import Strategy
from piezojax.models.signals import SignalSum
from piezojax.sim.loop import LoopParams, Scenario
from piezojax.sim.run import AUTO, online_metrics, simulate
from piezojax.sim.settings import SimSettings
from piezojax.studies.fit_plants import plant_dtype
from piezojax.studies.memory import gradient_bytes

#: The objective's cap on |e|/l (bounded once broken; 1.5 keeps a gradient through the barrier).
CAP = 1.5


@pytree_dataclass
class KnotDisturbance:
    r"""A piecewise-linear $\delta(t)$ [mN/s] through ``knots`` $c_j$ at $t_j = j\Delta$,
    $\Delta$ = ``spacing`` [s]; held at the last knot after the end. ``rate`` is the slope."""

    knots: Array
    spacing: Array

    def _locate(self, t):
        t = jnp.asarray(t)
        K = self.knots.shape[-1] - 1
        x = t / self.spacing
        i = jnp.clip(jnp.floor(x).astype(jnp.int32), 0, K - 1)
        return i, jnp.clip(x - i, 0.0, 1.0)

    def value(self, t: ArrayLike) -> Array:
        i, w = self._locate(t)
        return (1.0 - w) * self.knots[i] + w * self.knots[i + 1]

    def rate(self, t: ArrayLike) -> Array:
        i, _ = self._locate(t)
        return (self.knots[i + 1] - self.knots[i]) / self.spacing


def n_knots(t_end: float, spacing: float) -> int:
    """Knots covering $[0, t_\\mathrm{end}]$: ``ceil(t_end / spacing) + 1``."""
    return int(math.ceil(t_end / spacing - 1e-9)) + 1


def project(raw: Array, bound: ArrayLike, rate_bound: ArrayLike, spacing: float) -> Array:
    """Knots on the boundary of $\\{\\max|c| \\le D, \\max|\\Delta c|/\\Delta \\le R\\}$ along the ray
    through ``raw`` (module docstring)."""
    m = jnp.max(jnp.abs(raw))
    r = jnp.max(jnp.abs(jnp.diff(raw))) / spacing
    # a constant ray has no rate to bound (its factor is inf) and a zero ray stays zero (both
    # are): safe divisors under `where`, as bound/tiny overflowed and 0·inf made every knot NaN
    by_m = jnp.where(m > 0, bound / jnp.where(m > 0, m, 1), jnp.inf)
    by_r = jnp.where(r > 0, rate_bound / jnp.where(r > 0, r, 1), jnp.inf)
    scale = jnp.minimum(by_m, by_r)
    return raw * jnp.where(jnp.isfinite(scale), scale, 0)


def random_raw(key: Array, n: int, spacing: float, dtype=None, n_sines: int = 16,
               omega: tuple[float, float] = (0.2, 30.0)) -> Array:  # fmt: skip
    """Random smooth raw knots (the start distribution of the attack and of random search): a
    constant plus ``n_sines`` sines with N(0,1) amplitudes, log-uniform frequencies in ``omega``
    [rad/s] and uniform phases, sampled at the knots. Shape ``(n,)``."""
    k = jax.random.split(key, 4)
    t = jnp.arange(n, dtype=dtype) * spacing
    a = jax.random.normal(k[0], (n_sines,), dtype)
    w = jnp.exp(jax.random.uniform(k[1], (n_sines,), dtype, math.log(omega[0]), math.log(omega[1])))
    p = jax.random.uniform(k[2], (n_sines,), dtype, 0.0, 2 * math.pi)
    c = jax.random.normal(k[3], (), dtype)
    return c + jnp.sum(a * jnp.sin(w * t[:, None] + p), -1)


@dataclasses.dataclass(frozen=True)
class AttackSpec:
    """Static settings of the search: ``starts`` (vmapped), ``iterations`` per bound,
    ``learning_rate`` of Adam on the raw knots, knot ``spacing`` [s], ``rate_per_bound`` [1/s]
    ($R = $ rate_per_bound $\\cdot D$), ``beta`` of the smooth maximum, ``on_top``: add the
    attacker's δ to the configured disturbance instead of replacing it, ``seed``,
    ``bound`` [mN/s] the first upper bracket of the bisection, ``bisection_steps``,
    ``random_chunk`` scenarios per forward chunk of random search."""

    starts: int = 32
    iterations: int = 20
    learning_rate: float = 0.5
    spacing: float = 0.05
    rate_per_bound: float = 10.0
    beta: float = 300.0
    on_top: bool = False
    seed: int = 0
    bound: float = 4.0
    bisection_steps: int = 6
    max_doublings: int = 6
    random_chunk: int = 64
    soft_after: float = 0.0
    checkpoint: bool = False

    def __post_init__(self):
        for n, low in (("starts", 1), ("iterations", 1), ("bisection_steps", 0),
                       ("max_doublings", 0), ("random_chunk", 1), ("seed", 0)):  # fmt: skip
            v = getattr(self, n)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"attack.{n} must be an integer >= {low}, got {v!r}")
        for n in ("learning_rate", "spacing", "rate_per_bound", "beta", "bound"):
            v = getattr(self, n)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"attack.{n} must be a number > 0, got {v!r}")


def check_attack(spec: AttackSpec, settings: SimSettings, itemsize: int = 8) -> None:
    """Raise ``ValueError`` (``limits.TooLarge`` for sizes) naming the key where the search
    cannot run: knots ``spacing`` longer than ``t_end`` (the second knot past the horizon: the
    search would shape one partial straight segment), or ``starts`` whose memory cannot fit. Each start keeps its raw knots, Adam's two
    moments, the gradient and the projected knots (8 vectors of knots), and its reverse-mode
    gradient through the loop (``studies.memory.gradient_bytes``); the history keeps 2 numbers per
    iteration (64 bytes each as Python objects)."""
    if spec.spacing > settings.t_end:
        raise ValueError(
            f"'attack.spacing' = {spec.spacing:g} s is longer than simulation.t_end = "
            f"{settings.t_end:g} s: its second knot would lie past the horizon; use a spacing "
            f"of at most t_end (e.g. {settings.t_end / 20:g} s, 20 segments)"
        )
    nk = n_knots(settings.t_end, spec.spacing)
    per_start = 8 * nk * itemsize + gradient_bytes(settings, itemsize, spec.checkpoint)
    history = 2 * 64 * spec.iterations
    chunk = spec.random_chunk * (nk * itemsize * 4)
    what = (f"'attack.starts' = {spec.starts} ({nk} knots each, t_end = {settings.t_end:g} s, "
            "vmapped together)")  # fmt: skip
    remedy = ("use fewer starts, a shorter t_end, or attack.checkpoint = true (each start's "
              "gradient then keeps one block of steps)")  # fmt: skip
    if history > spec.starts * per_start:
        what, remedy = f"'attack.iterations' = {spec.iterations}", "use fewer iterations"
    limits.check_memory(spec.starts * per_start + history + chunk, what, remedy)


def _scenario_with(scenario: Scenario, knots: Array, spacing: float, on_top: bool) -> Scenario:
    dtype = knots.dtype
    d = KnotDisturbance(knots, jnp.asarray(spacing, dtype))
    return replace(scenario, disturbance=SignalSum((scenario.disturbance, d)) if on_top else d)


def evaluate_knots(params, scenario, settings, spec: AttackSpec, knots: Array,
                   gradient: Strategy = AUTO) -> dict:  # fmt: skip
    """``online_metrics`` of the loop under the disturbance ``knots`` (unbatched); ``gradient``
    how its derivative is computed (``piezojax.gradients``)."""
    sc = _scenario_with(scenario, knots, spec.spacing, spec.on_top)
    return online_metrics(
        params,
        sc,
        settings,
        beta=spec.beta,
        cap=CAP,
        checkpoint=spec.checkpoint,
        soft_after=spec.soft_after,
        gradient=gradient,
    )


def _objective(raw, bound, params, scenario, settings, spec, gradient):
    knots = project(raw, bound, spec.rate_per_bound * bound, spec.spacing)
    m = evaluate_knots(params, scenario, settings, spec, knots, gradient)
    ratio = jnp.where(m["finite"], m["max_abs_e"] / params.controller.l, jnp.inf)
    return m["soft_max_ratio"], ratio


def _make_step(settings: SimSettings, spec: AttackSpec, gradient: Strategy):
    import optax  # here, not at the top: 0.1 s of the start of every other command

    opt = optax.chain(optax.zero_nans(), optax.clip_by_global_norm(10.0),
                      optax.adam(spec.learning_rate))  # fmt: skip
    grad = jax.value_and_grad(_objective, has_aux=True)

    @jax.jit
    def update(raw, state, bound, params, scenario):
        def one(r, s):
            (obj, ratio), g = grad(r, bound, params, scenario, settings, spec, gradient)
            upd, s = opt.update(jax.tree.map(jnp.negative, g), s, r)  # ascent
            return optax.apply_updates(r, upd), s, obj, ratio

        return jax.vmap(one)(raw, state)

    return opt, update


_CACHE: dict = {}


def _compiled(settings, spec, gradient):
    key = (settings, spec, gradient)
    if key not in _CACHE:
        opt, update = _make_step(settings, spec, gradient)
        fwd = jax.jit(jax.vmap(lambda r, b, p, s: _objective(r, b, p, s, settings, spec, gradient),
                               in_axes=(0, None, None, None)))  # fmt: skip
        _CACHE[key] = (opt, update, fwd)
    return _CACHE[key]


def gradient_attack(params: LoopParams, scenario: Scenario, settings: SimSettings, spec: AttackSpec,
           bound: float, key: Array | None = None, stop_when_broken: bool = True,
           gradient: Strategy = AUTO) -> dict:  # fmt: skip
    """Gradient ascent at one bound $D$ from ``spec.starts`` random starts.

    Returns ``broken`` (max|e|/l ≥ 1 at some iterate), ``best_ratio`` (the largest exact
    max|e|/l seen), ``best_knots`` (its disturbance), ``simulations`` (gradient evaluations,
    starts × iterations run), ``history`` (best ratio per iteration), ``objective`` (the best
    start's smooth maximum per iteration), ``wall_time_s``. ``gradient``: how the ascent's
    gradient is computed (``piezojax.gradients``; the configuration's ``[simulation]`` keys).
    """
    dtype = plant_dtype(params.plant)
    check_attack(spec, settings, jnp.dtype(dtype).itemsize)
    n = n_knots(settings.t_end, spec.spacing)
    key = jax.random.PRNGKey(spec.seed) if key is None else key
    raw = jax.vmap(lambda k: random_raw(k, n, spec.spacing, dtype))(
        jax.random.split(key, spec.starts)
    )
    opt, update, _ = _compiled(settings, spec, gradient)
    state = jax.vmap(opt.init)(raw)
    b = jnp.asarray(bound, dtype)
    best, best_raw, hist, objs, sims = -np.inf, raw[0], [], [], 0
    t0 = time.perf_counter()
    for _ in range(spec.iterations):
        new_raw, state, obj, ratio = update(raw, state, b, params, scenario)
        sims += spec.starts
        r = np.asarray(ratio)
        i = int(np.argmax(np.where(np.isnan(r), np.inf, r)))
        if r[i] > best or not np.isfinite(r[i]):
            best, best_raw = float(r[i]), raw[i]  # ratio was measured at the pre-update iterate
        hist.append(best)
        objs.append(float(np.nanmax(np.asarray(obj))))
        raw = new_raw
        if stop_when_broken and best >= 1.0:
            break
    knots = project(best_raw, b, spec.rate_per_bound * b, spec.spacing)
    return dict(bound=float(bound), rate_bound=float(spec.rate_per_bound * bound),
                broken=bool(best >= 1.0), best_ratio=best, best_knots=np.asarray(knots),
                simulations=sims, history=hist, objective=objs, wall_time_s=time.perf_counter() - t0)  # fmt: skip


def random_search(params: LoopParams, scenario: Scenario, settings: SimSettings,
                  spec: AttackSpec, bound: float, n: int, key: Array | None = None) -> dict:  # fmt: skip
    """The best of ``n`` random disturbances at bound $D$ (the attack's start distribution,
    projected onto the bound); same keys as ``attack`` returns, ``simulations = n``."""
    dtype = plant_dtype(params.plant)
    check_attack(dataclasses.replace(spec, starts=1), settings, jnp.dtype(dtype).itemsize)
    nk = n_knots(settings.t_end, spec.spacing)
    key = jax.random.PRNGKey(spec.seed + 1_000_003) if key is None else key
    _, _, fwd = _compiled(settings, spec, AUTO)
    b = jnp.asarray(bound, dtype)
    best, best_raw = -np.inf, None
    t0 = time.perf_counter()
    C = spec.random_chunk
    for s0 in range(0, n, C):
        keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(s0, s0 + C))
        raw = jax.vmap(lambda k: random_raw(k, nk, spec.spacing, dtype))(keys)
        _, ratio = fwd(raw, b, params, scenario)
        r = np.asarray(ratio)[: min(C, n - s0)]
        i = int(np.argmax(np.where(np.isnan(r), np.inf, r)))
        if r[i] > best:
            best, best_raw = float(r[i]), raw[i]
    knots = project(best_raw, b, spec.rate_per_bound * b, spec.spacing)
    return dict(bound=float(bound), rate_bound=float(spec.rate_per_bound * bound),
                broken=bool(best >= 1.0), best_ratio=best, best_knots=np.asarray(knots),
                simulations=n, wall_time_s=time.perf_counter() - t0)  # fmt: skip


def without_attacker(params: LoopParams, scenario: Scenario, settings: SimSettings,
                     spec: AttackSpec) -> dict:  # fmt: skip
    """The loop with no attacker (δ = 0: the configured disturbance if ``spec.on_top``, none
    otherwise). The bisection's lower end D = 0 is this loop, so it must hold the barrier for
    a smallest breaking bound to exist. Returns ``ratio`` (max|e|/l, inf if non-finite),
    ``broken`` (ratio ≥ 1) and ``first_violation_time`` [s] (inf if none)."""
    zero = jnp.zeros(n_knots(settings.t_end, spec.spacing), plant_dtype(params.plant))
    m = evaluate_knots(params, scenario, settings, spec, zero)
    r = float(m["max_abs_e"] / params.controller.l) if bool(m["finite"]) else math.inf
    return dict(ratio=r, broken=bool(not r < 1.0),
                first_violation_time=float(m["first_violation_time"]))  # fmt: skip


def bisect(search, spec: AttackSpec, log=None) -> dict:
    """The smallest bound at which ``search(bound) -> dict(broken, ...)`` breaks the barrier:
    bracket from ``spec.bound`` (doubling until broken, at most ``max_doublings``; the lower
    end is D = 0, the loop without the attacker, which must hold: check it first with
    ``without_attacker``, as the CLI does), then ``bisection_steps`` halvings.
    Returns ``threshold`` (the smallest breaking bound found; inf if none), ``held_below``
    (the largest bound tested that held), every evaluation in ``history`` and the worst result
    at the threshold in ``at_threshold``."""
    history, lo, hi, at_hi = [], 0.0, None, None
    b = spec.bound
    for _ in range(spec.max_doublings + 1):
        r = search(b)
        history.append(r)
        if log:
            log(r)
        if r["broken"]:
            hi, at_hi = b, r
            break
        lo, b = b, 2 * b
    if hi is None:
        return dict(threshold=math.inf, held_below=lo, history=history, at_threshold=None)
    for _ in range(spec.bisection_steps):
        mid = 0.5 * (lo + hi)
        r = search(mid)
        history.append(r)
        if log:
            log(r)
        if r["broken"]:
            hi, at_hi = mid, r
        else:
            lo = mid
    return dict(threshold=hi, held_below=lo, history=history, at_threshold=at_hi)


def simulate_knots(params, scenario, settings, spec: AttackSpec, knots: ArrayLike):
    """The full trajectory (``simulate``) under the disturbance ``knots`` (for plots/CSV)."""
    knots = jnp.asarray(knots, plant_dtype(params.plant))
    sc = _scenario_with(scenario, knots, spec.spacing, spec.on_top)
    return simulate(params, sc, settings, check=False)
