r"""Gain tuning by gradient descent through the closed loop over batched scenarios.

What is tuned, and how every optimiser step stays feasible: ``studies.gains`` (``GainMap``, a
log-box map of an unconstrained $z$). What is minimised: ``studies.objective`` (the
per-scenario cost $J$ from ``sim.run.online_metrics``, aggregated as the mean or the
CVaR). This module holds the run: the scenario sets, the compiled pieces (``Tuner``), Adam on
$z$ (``tune``) and the random search in the same box (``random_search``).

**NaN-safety.** Per-scenario values and gradients are computed by ``vmap(value_and_grad)``;
a scenario whose simulation went non-finite, or whose value or gradient is not finite, is
dropped from the aggregate and counted (``history["nonfinite"]``), never averaged in.

Sets: training, validation and test scenarios are drawn once from
``fold_in(fold_in(PRNGKey(seed), tag), i)`` (tags 1, 2, 3); the test set is only evaluated
before and after tuning. The gains returned are those of the best validation objective
(evaluated with the exact law: the sliding-mode sign is smoothed, ``sign_eps``, only in the
training objective).

Units: gains as in ``controllers`` and ``observer``; ISE mN²·s, effort $\int v^2 dt$ V²/s.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from piezojax import limits
from piezojax._pytree import replace
from piezojax.gradients.strategy import Strategy
from piezojax.sim.loop import LoopParams, Scenario
from piezojax.sim.run import AUTO, simulate
from piezojax.sim.settings import SimSettings
from piezojax.studies.fit_plants import plant_dtype
from piezojax.studies.gains import GainMap, gain_values
from piezojax.studies.memory import gradient_bytes
from piezojax.studies.objective import (
    REPORTED,
    Objective,
    aggregate_weights,
    normalisers,
    scenario_cost,
    scenario_metrics,
    summary,
    training_params,
)
from piezojax.studies.scenarios import (
    Draw,
    ScenarioDistribution,
    draw_bytes,
    draw_keyed,
    noise_sequence,
)

if TYPE_CHECKING:
    import optax

SCHEDULES = ("constant", "cosine", "exponential")
AGGREGATES = ("mean", "cvar")
SET_TAGS = dict(train=1, validation=2, test=3)


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    """A tuning run: the gain map, the scenario distribution, the set sizes and seed, the
    objective and the optimiser (optax Adam on ``z`` with a ``schedule`` from
    ``learning_rate``, gradient clipping at ``clip_norm``, ``batch`` scenarios per step drawn
    without replacement from the training set, ``eval_every`` steps between validations)."""

    gains: GainMap
    distribution: ScenarioDistribution = ScenarioDistribution()
    objective: Objective = Objective()
    n_train: int = 64
    n_validation: int = 32
    n_test: int = 128
    seed: int = 0
    minibatch_seed: int | None = None
    iterations: int = 100
    batch: int = 16
    learning_rate: float = 0.1
    schedule: str = "cosine"
    clip_norm: float = 1.0
    eval_every: int = 5
    aggregate: str = "mean"
    cvar_alpha: float = 0.2
    checkpoint: bool = False
    chunk: int = 64

    def __post_init__(self):
        for n in ("n_train", "n_validation", "n_test", "iterations", "batch", "eval_every",
                  "chunk"):  # fmt: skip
            v = getattr(self, n)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"tune.{n} must be an integer >= 1, got {v!r}")
        for n in ("seed", "minibatch_seed"):  # NumPy's generators take seeds >= 0 only
            v = getattr(self, n)
            if n == "minibatch_seed" and v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"tune.{n} must be an integer >= 0, got {v!r}")
        if self.batch > self.n_train:
            raise ValueError(f"tune.batch = {self.batch} exceeds the training set ({self.n_train})")
        for n in ("learning_rate", "clip_norm"):
            v = getattr(self, n)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"tune.{n} must be a number > 0, got {v!r}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"tune.schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if self.aggregate not in AGGREGATES:
            raise ValueError(f"tune.aggregate must be one of {AGGREGATES}, got {self.aggregate!r}")
        if not 0.0 < self.cvar_alpha <= 1.0:
            raise ValueError(f"tune.cvar_alpha must be in (0, 1], got {self.cvar_alpha!r}")

    def set_size(self, name: str) -> int:
        return dict(train=self.n_train, validation=self.n_validation, test=self.n_test)[name]


def e0_bound(dist: ScenarioDistribution, params: LoopParams, scenario: Scenario) -> float:
    """$\\sup|e(0)|$ [mN] over the distribution's scenarios (what ``l`` must exceed)."""
    frac = dist.max_initial_error()
    if frac is not None:
        return frac * float(params.controller.l)
    return abs(float(scenario.f0) - float(scenario.reference.value(0.0)))


# --------------------------------------------------------------------------------------------
# Scenario sets


#: The config key of each set's size (``TuneSpec.set_size``), for messages.
SET_KEYS = dict(train="tune.sets.train", validation="tune.sets.validation", test="tune.sets.test")


def _set_bytes(spec: TuneSpec, name: str, draw_bytes: int) -> int:
    """An upper bound of one ``name``-set scenario's memory [bytes]: the drawn scenario three
    times (the set, ``draw_keyed``'s temporaries and a chunk's copy), its evaluated metrics
    before and after tuning (10 numbers, each kept per chunk and concatenated), and for the
    test set its per-scenario lists in ``tune.json`` (9 metrics x 2 as Python floats and JSON
    text, 64 bytes each)."""
    return 3 * draw_bytes + 2 * 2 * 10 * 8 + (2 * 9 * 64 if name == "test" else 0)


def check_tune_size(spec: TuneSpec, params: LoopParams, scenario: Scenario,
                    settings: SimSettings, sets: tuple[str, ...] = tuple(SET_TAGS)) -> None:  # fmt: skip
    """Raise ``limits.TooLarge`` (a ``ValueError``) naming the key if a tuning run cannot fit
    in memory, before anything is drawn: the scenario ``sets`` (``tune.sets.*``, and int32
    indices), the gradient of a minibatch (``tune.batch``: ``studies.memory.gradient_bytes`` per
    scenario) and the history (``tune.iterations``: 4 entries per iteration, 3 and a gain
    vector per validation, 64 bytes each as Python objects and in ``tune.json``)."""
    itemsize = jnp.dtype(plant_dtype(params.plant)).itemsize
    s = with_delay(settings, spec)
    per_draw = draw_bytes(spec.distribution, params, scenario, s.t_end)
    sizes = {name: spec.set_size(name) * _set_bytes(spec, name, per_draw) for name in sets}
    grad = spec.batch * gradient_bytes(s, itemsize, spec.checkpoint)
    n_val = spec.iterations // spec.eval_every + 2
    history = 64 * (4 * spec.iterations + n_val * (3 + spec.gains.dim))
    total = sum(sizes.values()) + grad + history
    # name the key that takes the most
    parts = {**{SET_KEYS[k]: v for k, v in sizes.items()}, "tune.batch": grad,
             "tune.iterations": history}  # fmt: skip
    key = max(parts, key=parts.get)
    value = {"tune.batch": spec.batch, "tune.iterations": spec.iterations,
             **{SET_KEYS[k]: spec.set_size(k) for k in sets}}[key]  # fmt: skip
    remedy = {"tune.batch": "use a smaller tune.batch, a shorter t_end, or tune.checkpoint = "
              "true (the gradient then keeps one block of steps)",
              "tune.iterations": "use fewer iterations (or tune in several runs, each from the "
              "gains of the last tuned.toml)"}.get(key, "use smaller tune.sets")  # fmt: skip
    limits.check_memory(total, f"'{key}' = {value} (with the rest of the tuning run)", remedy)
    for name in sets:
        n = spec.set_size(name)
        limits.check_int32(n, f"'{SET_KEYS[name]}' = {n}", "use a smaller set")


def draw_set(spec: TuneSpec, name: str, params: LoopParams, scenario: Scenario,
             t_end: float) -> Draw:  # fmt: skip
    """The fixed ``name`` set ("train", "validation", "test") as one batched ``Draw`` (refused
    with ``limits.TooLarge`` where it cannot fit in memory)."""
    n = spec.set_size(name)
    per = _set_bytes(spec, name, draw_bytes(spec.distribution, params, scenario, t_end))
    limits.check_memory(n * per, f"'{SET_KEYS[name]}' = {n}", "use a smaller set")
    limits.check_int32(n, f"'{SET_KEYS[name]}' = {n}", "use a smaller set")
    key = jax.random.fold_in(jax.random.PRNGKey(spec.seed), SET_TAGS[name])
    idx = jnp.arange(spec.set_size(name))
    return draw_keyed(key, idx, spec.distribution, params, scenario, t_end)


def _take(tree, idx):
    return jax.tree.map(lambda a: a[idx], tree)


def _size(d: Draw) -> int:
    return int(jax.tree.leaves(d)[0].shape[0])


def with_delay(settings: SimSettings, spec: TuneSpec) -> SimSettings:
    """``settings`` with a sensor-delay buffer long enough for the distribution's delays."""
    d = spec.distribution.delay_max
    return settings if settings.max_delay >= d else settings.replace(max_delay=d)


def trajectory(params: LoopParams, d: Draw, settings: SimSettings, spec: TuneSpec):
    """The full ``simulate`` trajectory of drawn scenario ``d`` (unbatched) under ``params``'
    gains, with the same noise and delay as the tuning objective saw (for figures)."""
    s = with_delay(settings, spec)
    p = replace(d.params, observer=params.observer, controller=params.controller)
    noise = noise_sequence(d, s.n_steps + 1)
    return simulate(p, d.scenario, s, noise, check=False, delay=d.delay if s.max_delay else None)


class Tuner:
    """Compiled pieces of one tuning problem (built once per spec/settings/base)."""

    def __init__(self, spec: TuneSpec, params: LoopParams, scenario: Scenario,
                 settings: SimSettings, gradient: Strategy = AUTO):  # fmt: skip
        settings = with_delay(settings, spec)
        self.spec, self.base, self.scenario, self.settings = spec, params, scenario, settings
        gm, obj, T = spec.gains, spec.objective, settings.t_end

        def metrics(z, d, smooth):
            p = gm(self.base, z)
            p = training_params(p, obj) if smooth else p
            return scenario_metrics(p, d, settings, obj, spec.checkpoint, gradient)

        def cost_one(z, d, norm):
            m = metrics(z, d, True)
            return scenario_cost(m, obj, norm, T), m["finite"]

        def grad_step(z, batch, norm):
            (cost, fin), g = jax.vmap(jax.value_and_grad(cost_one, has_aux=True),
                                      in_axes=(None, 0, None))(z, batch, norm)  # fmt: skip
            ok = fin & jnp.isfinite(cost) & jnp.all(jnp.isfinite(g), axis=1)
            w = aggregate_weights(cost, ok, spec)
            value = jnp.sum(w * jnp.where(ok, cost, 0.0))
            grad = jnp.sum(w[:, None] * jnp.where(ok[:, None], g, 0.0), axis=0)
            return value, grad, ~ok

        def evaluate_chunk(z, batch):
            return jax.vmap(lambda d: metrics(z, d, False), in_axes=(0,))(batch)

        self._grad_step = jax.jit(grad_step)
        self._evaluate = jax.jit(evaluate_chunk)
        self._evaluate_many = jax.jit(jax.vmap(evaluate_chunk, in_axes=(0, None)))

    def evaluate(self, z, draws: Draw) -> dict[str, np.ndarray]:
        """Per-scenario metrics (``REPORTED``) of gains ``z`` on ``draws``, in chunks."""
        return self._chunked(self._evaluate, z, draws)

    def evaluate_many(self, zs, draws: Draw) -> dict[str, np.ndarray]:
        """``evaluate`` for a batch of gain vectors ``zs`` (shape ``(k, dim)``): arrays ``(k, n)``."""
        return self._chunked(self._evaluate_many, zs, draws)

    def _chunked(self, fn, z, draws: Draw) -> dict[str, np.ndarray]:
        out = []
        n, C = _size(draws), self.spec.chunk
        eta = limits.Eta(f"evaluating {n} scenarios", "interrupt it (Ctrl-C) and use smaller "
                         "tune.sets", unit="scenarios")  # fmt: skip
        t1 = None  # after the first chunk, which may include compilation
        for s in range(0, n, C):
            m = fn(jnp.asarray(z), _take(draws, slice(s, s + C)))
            out.append({k: np.asarray(m[k]) for k in (*REPORTED, "soft_max_ratio")})
            if t1 is None:
                t1, n1 = time.perf_counter(), min(s + C, n)
            else:
                eta.update(min(s + C, n) - n1, n - n1, time.perf_counter() - t1)
        return {k: np.concatenate([o[k] for o in out], axis=-1) for k in out[0]}

    def cost(self, m: dict, norm: dict) -> tuple[float, int]:
        """The aggregate objective of evaluated metrics (exact law) and its non-finite count."""
        c = np.asarray(scenario_cost({k: jnp.asarray(v) for k, v in m.items()},
                                     self.spec.objective, norm, self.settings.t_end))  # fmt: skip
        ok = np.asarray(m["finite"]) & np.isfinite(c)
        if not ok.any():
            return math.nan, int(ok.size)
        w = np.asarray(aggregate_weights(jnp.asarray(c), jnp.asarray(ok), self.spec))
        return float(np.sum(w * np.where(ok, c, 0.0))), int((~ok).sum())


# --------------------------------------------------------------------------------------------
# The two searches


def _schedule(spec: TuneSpec):
    import optax  # here, not at the top: 0.1 s of the start of every command that does not tune

    lr, n = spec.learning_rate, spec.iterations
    if spec.schedule == "constant":
        return optax.constant_schedule(lr)
    if spec.schedule == "cosine":
        return optax.cosine_decay_schedule(lr, n, alpha=0.05)
    return optax.exponential_decay(lr, n, 0.05)


def optimizer(spec: TuneSpec) -> optax.GradientTransformation:
    """Gradient clipping then Adam with the spec's schedule."""
    import optax

    return optax.chain(optax.clip_by_global_norm(spec.clip_norm), optax.adam(_schedule(spec)))


def _progress(total: int, desc: str, enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, file=sys.stderr, leave=False, dynamic_ncols=True)


@dataclasses.dataclass
class TuneResult:
    """What ``tune`` returns: initial and tuned gains (``z`` and values), the history, the
    normalisers, the metrics of every set before and after, simulation counts and timings."""

    gains_initial: dict
    gains_tuned: dict
    z_initial: np.ndarray
    z_tuned: np.ndarray
    params_tuned: LoopParams
    history: dict
    norm: dict
    metrics: dict
    simulations: dict
    wall_time_s: float


def tune(spec: TuneSpec, params: LoopParams, scenario: Scenario, settings: SimSettings,
         progress: bool = True, log: Callable[[str], None] | None = None,
         sets: dict | None = None, tuner: Tuner | None = None,
         norm: dict | None = None, long_run_s: float | None = None,
         gradient: Strategy = AUTO) -> TuneResult:  # fmt: skip
    """Tune ``spec.gains`` from the gains in ``params`` (module docstring).

    ``sets`` (optional): pre-drawn ``{"train", "validation", "test"}`` draws (default: drawn from
    ``spec.seed``); ``tuner`` a ``Tuner`` to reuse (same spec, settings and base); ``norm`` the
    objective's ``ise0``/``effort0`` (default: the initial gains' training means; pass one law's
    to give several laws the same objective). ``history["z"]`` holds the gains' ``z`` at every
    validation. A run that cannot fit in memory is refused before anything is drawn
    (``check_tune_size``); one projected, after its first iterations, to take longer than
    ``long_run_s`` (default ``limits.LONG_RUN_S``) says how long in a ``UserWarning``.
    ``gradient``: how the objective's gradient is computed (``piezojax.gradients``)."""
    import optax

    t0 = time.perf_counter()
    check_tune_size(spec, params, scenario, settings, () if sets is not None else tuple(SET_TAGS))
    gm = spec.gains
    gm.check(params)
    z0 = gm.inverse(params)
    tuner = Tuner(spec, params, scenario, settings, gradient) if tuner is None else tuner
    if sets is None:
        sets = {k: draw_set(spec, k, params, scenario, settings.t_end) for k in SET_TAGS}
    before = {k: tuner.evaluate(z0, v) for k, v in sets.items()}
    norm = normalisers(before["train"]) if norm is None else dict(norm)
    opt = optimizer(spec)
    z = jnp.asarray(z0)
    state = opt.init(z)
    rng = np.random.default_rng(spec.seed if spec.minibatch_seed is None else spec.minibatch_seed)
    n_train = spec.n_train
    hist = dict(iteration=[], train=[], nonfinite=[], validation_iteration=[], validation=[],
                validation_nonfinite=[], simulations=[], z=[np.asarray(z0)])  # fmt: skip
    best_val_c, nb0 = tuner.cost(before["validation"], norm)
    best_val = z
    hist["validation_iteration"].append(0)
    hist["validation"].append(best_val_c)
    hist["validation_nonfinite"].append(nb0)
    order, pos, sims = rng.permutation(n_train), 0, 0
    bar = _progress(spec.iterations, f"tune {settings.t_end:g} s x {spec.batch}", progress)
    eta = limits.Eta(f"tuning for {spec.iterations} iterations",
                     "interrupt it (Ctrl-C) and use fewer tune.iterations", long_run_s,
                     "iterations")  # fmt: skip
    t1 = None  # after the first iteration, which compiles the gradient step
    for it in range(1, spec.iterations + 1):
        if pos + spec.batch > n_train:
            order, pos = rng.permutation(n_train), 0
        idx = order[pos : pos + spec.batch]
        pos += spec.batch
        value, g, bad = tuner._grad_step(z, _take(sets["train"], jnp.asarray(idx)), norm)
        sims += spec.batch
        upd, state = opt.update(g, state, z)
        z = optax.apply_updates(z, upd)
        n_bad = int(np.sum(np.asarray(bad)))
        hist["iteration"].append(it)
        hist["train"].append(float(value))
        hist["nonfinite"].append(n_bad)
        hist["simulations"].append(sims)
        if n_bad and log:
            bad_idx = np.asarray(idx)[np.asarray(bad)].tolist()
            log(f"iteration {it}: {n_bad} training scenario(s) non-finite, left out: {bad_idx}")
        if it % spec.eval_every == 0 or it == spec.iterations:
            c, nb = tuner.cost(tuner.evaluate(z, sets["validation"]), norm)
            hist["validation_iteration"].append(it)
            hist["validation"].append(c)
            hist["validation_nonfinite"].append(nb)
            hist["z"].append(np.asarray(z))
            if nb == 0 and c < best_val_c:
                best_val, best_val_c = z, c
        if bar is not None:
            bar.set_postfix(train=f"{float(value):.4g}", val=f"{hist['validation'][-1]:.4g}")
            bar.update()
        if t1 is None:
            t1 = time.perf_counter()
        else:
            eta.update(it - 1, spec.iterations - 1, time.perf_counter() - t1)
    if bar is not None:
        bar.close()
    z_best = np.asarray(best_val)
    p_best = gm(params, jnp.asarray(z_best))
    after = {k: tuner.evaluate(z_best, v) for k, v in sets.items()}
    metrics = {}
    for k in SET_TAGS:
        cb, nb = tuner.cost(before[k], norm)
        ca, na = tuner.cost(after[k], norm)
        metrics[k] = dict(before=dict(summary(before[k]), objective=cb),
                          after=dict(summary(after[k]), objective=ca),
                          per_scenario_before=before[k], per_scenario_after=after[k])  # fmt: skip
    n_val_evals = len(hist["validation"])
    return TuneResult(
        gains_initial=gain_values(gm, params), gains_tuned=gain_values(gm, p_best),
        z_initial=np.asarray(z0), z_tuned=z_best, params_tuned=p_best, history=hist, norm=norm,
        metrics=metrics,
        simulations=dict(gradient=sims, validation=n_val_evals * spec.n_validation,
                         best_validation_objective=best_val_c),
        wall_time_s=time.perf_counter() - t0,
    )  # fmt: skip


def random_search(spec: TuneSpec, params: LoopParams, scenario: Scenario, settings: SimSettings,
                  n_candidates: int, seed: int = 0, draws: Draw | None = None,
                  norm: dict | None = None, tuner: Tuner | None = None,
                  block: int = 8) -> dict:  # fmt: skip
    """``n_candidates`` gain vectors drawn uniformly in the map's coordinates
    ($\\mathrm{sigmoid}(z_i) \\sim U(0, 1)$: the same box as ``tune``), each evaluated on the
    whole of ``draws`` (default: the training set) with the exact law; a candidate under which
    any scenario goes non-finite scores inf. Returns the candidates' objectives in draw order, the best-so-far curve against the number of simulations
    (candidates × scenarios) and the best candidate."""
    gm = spec.gains
    tuner = Tuner(spec, params, scenario, settings) if tuner is None else tuner
    draws = draw_set(spec, "train", params, scenario, settings.t_end) if draws is None else draws
    if norm is None:
        norm = normalisers(tuner.evaluate(gm.inverse(params), draws))
    rng = np.random.default_rng(seed)
    u = rng.uniform(1e-9, 1 - 1e-9, (n_candidates, gm.dim))
    zs = np.log(u / (1.0 - u))
    costs = np.empty(n_candidates)
    for s in range(0, n_candidates, block):
        m = tuner.evaluate_many(zs[s : s + block], draws)
        for j in range(m["ise"].shape[0]):
            c, n_bad = tuner.cost({k: v[j] for k, v in m.items()}, norm)
            costs[s + j] = c if n_bad == 0 else np.inf  # a candidate that diverges anywhere loses
    n = _size(draws)
    best = np.minimum.accumulate(np.where(np.isfinite(costs), costs, np.inf))
    i = int(np.argmin(np.where(np.isfinite(costs), costs, np.inf)))
    return dict(costs=costs, zs=zs, best_so_far=best, simulations=(np.arange(n_candidates) + 1) * n,
                best_z=zs[i], best_gains=gain_values(gm, gm(params, jnp.asarray(zs[i]))),
                best_cost=float(best[-1]))  # fmt: skip
