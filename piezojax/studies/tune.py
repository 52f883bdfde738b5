r"""Gain tuning by gradient descent through the closed loop over batched scenarios.

What is tuned: any subset of the controller gains ``l k1 k2 L1 M1 L2 M2`` (barrier law),
``k_p k_i`` (PI+FF), ``beta alpha`` (SMC+FF) and the observer's ``theta l_o k_o``, each inside a
box $[x_\mathrm{lo}, x_\mathrm{hi}]$ from the configuration.

**Feasibility by construction** (``GainMap``). The optimiser moves an unconstrained vector
$z \in \mathbb{R}^d$; gain $i$ is

$$ x_i = \exp\big(\log a_i + (\log b_i - \log a_i)\,\mathrm{sigmoid}(z_i)\big) \in [a_i, b_i], $$

log-uniform in its *effective* box $[a_i, b_i]$: the configured box intersected with the
feasible region given the gains computed before it (in the order ``theta l_o k_o l k1 k2 L1 M1
L2 M2 k_p k_i beta alpha``):

- observer: $S \succ 0 \iff k_o l_o < \theta^3$ (SPEC §2), kept with a margin
  $k_o l_o \le \rho\,\theta^3$, $\rho = 1 -$ ``margin``: $b_{k_o} = \min(b, \rho\theta^3/l_o)$;
  with $k_o$ fixed, $b_{l_o} = \min(b, \rho\theta^3/k_o)$; with both fixed,
  $a_\theta = \max(a, (k_o l_o/\rho)^{1/3})$. $S \succ 0$ implies $\Lambda - KC$ Hurwitz;
- saturations: $a_{M} = \max(a, (1 + \text{margin}) L)$ (or $b_L = \min(b, M/(1+\text{margin}))$
  with $M$ fixed), so $M > L > 0$;
- barrier: $a_l = \max(a, (1 + \text{margin})\,\sup|e(0)|)$ over the scenario distribution
  (Assumption 4 for every scenario it can draw);
- every gain positive ($a_i > 0$).

Since every $x_i$ lies in a closed interval inside the open feasible set, no value of $z$ —
so no optimiser step, whatever its size — leaves the region (tested). ``GainMap.check`` verifies
at set-up that every effective box is non-empty at every corner of the box (else a
``ConfigError`` says which bound to move). Random search draws $\mathrm{sigmoid}(z_i) \sim
U(0, 1)$: the same box, the same map.

**Objective** per scenario (``Objective``), from ``sweep.online_metrics``:

$$ J = w_e\,\frac{\mathrm{ISE}}{\mathrm{ISE}_0} + w_v\,\frac{\int v^2 dt}{E_0}
   + w_u\,\frac1T\!\int\!\Big(\frac{\max(|u| - u_\mathrm{lim}, 0)}{u_\mathrm{lim}}\Big)^2 dt
   + w_b\,\psi(r), $$

$\mathrm{ISE}_0$, $E_0$ the training-set means under the initial gains (so each term is 1 at the
start), $r$ the smooth maximum of $|e|/l$ (``soft_max_ratio``, capped at 1.5) and
$\psi(r) = -\log(1 - s^2)$, $s = (r - r_\mathrm{on})/(1 - r_\mathrm{on})$ for $r > r_\mathrm{on}$
(0 below; continued linearly past $s = 0.95$ so that a broken barrier keeps a finite gradient):
a penalty that grows without bound as $\max|e|$ approaches $l$. Aggregated over the batch as
the mean or as $\mathrm{CVaR}_\alpha$ (the mean of the worst $\lceil \alpha n \rceil$).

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

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array

from piezojax import limits
from piezojax._pytree import replace
from piezojax.sim.loop import LoopParams, Scenario, SimSettings
from piezojax.sim.online import online_metrics
from piezojax.studies.scenarios import Draw, ScenarioDistribution, draw_keyed

#: Every tunable gain, in the order the map computes them (later bounds depend on earlier gains).
ORDER = ("theta", "l_o", "k_o", "l", "k1", "k2", "L1", "M1", "L2", "M2", "k_p", "k_i", "beta",
         "alpha")  # fmt: skip
OBSERVER_GAINS = ("theta", "l_o", "k_o")
#: The controller gains each law reads (what makes sense to tune for it).
LAW_GAINS = {
    "blf": ("l", "k1", "k2", "L1", "M1", "L2", "M2"),
    "blf_full_state": ("l", "k1", "k2", "L1", "M1", "L2", "M2"),
    "pi_ff": ("k_p", "k_i"),
    "smc_ff": ("beta", "alpha"),
}
SCHEDULES = ("constant", "cosine", "exponential")
AGGREGATES = ("mean", "cvar")
SET_TAGS = dict(train=1, validation=2, test=3)
#: Reported per-scenario metrics (``online_metrics`` names).
REPORTED = ("ise", "iae", "max_abs_e", "ise_u_dot", "max_abs_u", "max_abs_u_dot",
            "voltage_excess", "barrier_held", "finite")  # fmt: skip


def _gain(params: LoopParams, name: str) -> Array:
    src = params.observer if name in OBSERVER_GAINS else params.controller
    return getattr(src, name)


# --------------------------------------------------------------------------------------------
# The feasible reparametrisation


@dataclasses.dataclass(frozen=True)
class GainMap:
    """$z \\mapsto$ gains, feasible by construction (module docstring). Static and hashable.

    ``names``: the tuned gains (in ``ORDER``); ``box``: their ``(low, high)``; ``e0_max``
    [mN]: $\\sup|e(0)|$ over the scenarios (bounds ``l`` from below); ``margin``: relative
    distance kept from the boundaries ($k_o l_o \\le (1 - m)\\theta^3$, $M \\ge (1 + m) L$,
    $l \\ge (1 + m) e_0$)."""

    names: tuple[str, ...]
    box: tuple[tuple[float, float], ...]
    e0_max: float = 0.0
    margin: float = 1e-3

    def __post_init__(self):
        names = tuple(n for n in ORDER if n in self.names)
        unknown = set(self.names) - set(ORDER)
        if unknown:
            raise ValueError(
                f"unknown tunable gains {sorted(unknown)}; tunable: {', '.join(ORDER)}"
            )
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"tuned gains listed twice: {self.names}")
        if len(self.box) != len(self.names):
            raise ValueError("one (low, high) box per tuned gain")
        box = dict(zip(self.names, self.box, strict=True))
        for n, (lo, hi) in box.items():
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
                raise ValueError(f"box of {n} must be 0 < low < high (finite), got [{lo}, {hi}]")
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "box", tuple((float(box[n][0]), float(box[n][1])) for n in names))

    @property
    def dim(self) -> int:
        return len(self.names)

    def bounds(self, params: LoopParams, z: Array) -> tuple[LoopParams, dict]:
        """The gains of ``z`` written into ``params`` and each gain's effective ``(a, b)``."""
        rho = 1.0 - self.margin
        val = {n: _gain(params, n) for n in ORDER}
        eff = {}
        tuned = set(self.names)
        for i, n in enumerate(self.names):
            lo, hi = (jnp.asarray(x, z.dtype) for x in self.box[i])
            if n == "theta" and not {"l_o", "k_o"} & tuned:
                lo = jnp.maximum(lo, jnp.cbrt(val["k_o"] * val["l_o"] / rho))
            if n == "l_o" and "k_o" not in tuned:
                hi = jnp.minimum(hi, rho * val["theta"] ** 3 / val["k_o"])
            if n == "k_o":
                hi = jnp.minimum(hi, rho * val["theta"] ** 3 / val["l_o"])
            if n == "l":
                lo = jnp.maximum(lo, (1.0 + self.margin) * self.e0_max)
            for L, M in (("L1", "M1"), ("L2", "M2")):
                if n == M:
                    lo = jnp.maximum(lo, (1.0 + self.margin) * val[L])
                if n == L and M not in tuned:
                    hi = jnp.minimum(hi, val[M] / (1.0 + self.margin))
            eff[n] = (lo, hi)
            s = jax.nn.sigmoid(z[i])
            x = jnp.exp(jnp.log(lo) + (jnp.log(hi) - jnp.log(lo)) * s)
            val[n] = jnp.clip(x, lo, hi)  # exp(log) may round a hair outside [lo, hi]
        return self._write(params, val), eff

    def __call__(self, params: LoopParams, z: Array) -> LoopParams:
        """``params`` with the tuned gains set from ``z`` (shape ``(dim,)``)."""
        return self.bounds(params, z)[0]

    def _write(self, params: LoopParams, val: dict) -> LoopParams:
        obs = {n: val[n] for n in OBSERVER_GAINS if n in self.names}
        ctl = {n: val[n] for n in self.names if n not in OBSERVER_GAINS}
        return replace(params, observer=replace(params.observer, **obs),
                       controller=replace(params.controller, **ctl))  # fmt: skip

    def inverse(self, params: LoopParams) -> np.ndarray:
        """The ``z`` of the gains in ``params`` (``ValueError`` if one is outside its effective
        box): where tuning starts."""
        z = np.zeros(self.dim)
        p = params
        for i, n in enumerate(self.names):
            _, eff = self.bounds(p, jnp.asarray(z))
            lo, hi = (float(x) for x in eff[n])
            x = float(_gain(params, n))
            if not lo < x < hi:
                raise ValueError(
                    f"initial {n} = {x:.6g} is outside its feasible box ({lo:.6g}, {hi:.6g}); "
                    f"widen tune.box.{n} or change the initial gain"
                )
            s = (math.log(x) - math.log(lo)) / (math.log(hi) - math.log(lo))
            z[i] = math.log(s / (1.0 - s))
        return z

    def check(self, params: LoopParams) -> None:
        """Raise ``ValueError`` if some effective box is empty at some corner of the box."""
        d = self.dim
        if d == 0:
            raise ValueError("no gains to tune: list some in tune.gains")
        corners = np.array(np.meshgrid(*[[-np.inf, np.inf]] * d, indexing="ij")).reshape(d, -1).T
        if len(corners) > 4096:  # 13+ gains: random corners
            rng = np.random.default_rng(0)
            corners = np.where(rng.random((4096, d)) < 0.5, -np.inf, np.inf)
        eff = jax.vmap(lambda z: self.bounds(params, z)[1])(jnp.asarray(corners))
        for n in self.names:
            lo, hi = (np.asarray(x) for x in eff[n])
            bad = ~(lo < hi)
            if bad.any():
                raise ValueError(
                    f"the feasible box of {n} is empty for some gains in the box (e.g. "
                    f"[{lo[bad][0]:.6g}, {hi[bad][0]:.6g}]); narrow the boxes of the gains it "
                    "depends on (k_o l_o < theta^3, M > L, l > max|e(0)|) or widen its own"
                )


# --------------------------------------------------------------------------------------------
# Objective and settings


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
    indices), the gradient of a minibatch (``tune.batch``: ``sweep.gradient_bytes`` per
    scenario) and the history (``tune.iterations``: 4 entries per iteration, 3 and a gain
    vector per validation, 64 bytes each as Python objects and in ``tune.json``)."""
    from piezojax.studies.scenarios import draw_bytes
    from piezojax.studies.sweep import gradient_bytes

    itemsize = jnp.dtype(jnp.result_type(params.plant.A)).itemsize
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
    from piezojax.studies.scenarios import draw_bytes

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
                     checkpoint: bool = False) -> dict[str, Array]:  # fmt: skip
    """``online_metrics`` of one drawn scenario under ``params``' gains (the drawn plant kept)."""
    p = replace(d.params, observer=params.observer, controller=params.controller)
    return online_metrics(p, d.scenario, settings, d.noise_std, d.noise_key, beta=obj.beta,
                          cap=1.5, checkpoint=checkpoint, delay=d.delay,
                          u_limit=obj.u_limit)  # fmt: skip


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


def _train_params(params: LoopParams, obj: Objective) -> LoopParams:
    """The training objective's law: the sliding-mode sign smoothed by ``sign_eps``."""
    if params.controller.kind != "smc_ff":
        return params
    eps = jnp.asarray(obj.sign_eps, params.controller.sign_eps.dtype)
    return replace(params, controller=replace(params.controller, sign_eps=eps))


def with_delay(settings: SimSettings, spec: TuneSpec) -> SimSettings:
    """``settings`` with a sensor-delay buffer long enough for the distribution's delays."""
    d = spec.distribution.delay_max
    return settings if settings.max_delay >= d else settings.replace(max_delay=d)


def trajectory(params: LoopParams, d: Draw, settings: SimSettings, spec: TuneSpec):
    """The full ``simulate`` trajectory of drawn scenario ``d`` (unbatched) under ``params``'
    gains, with the same noise and delay as the tuning objective saw (for figures)."""
    from piezojax.sim.loop import simulate
    from piezojax.studies.scenarios import noise_sequence

    s = with_delay(settings, spec)
    p = replace(d.params, observer=params.observer, controller=params.controller)
    noise = noise_sequence(d, s.n_steps + 1)
    return simulate(p, d.scenario, s, noise, check=False, delay=d.delay if s.max_delay else None)


class Tuner:
    """Compiled pieces of one tuning problem (built once per spec/settings/base)."""

    def __init__(self, spec: TuneSpec, params: LoopParams, scenario: Scenario,
                 settings: SimSettings):  # fmt: skip
        settings = with_delay(settings, spec)
        self.spec, self.base, self.scenario, self.settings = spec, params, scenario, settings
        gm, obj, T = spec.gains, spec.objective, settings.t_end

        def metrics(z, d, smooth):
            p = gm(self.base, z)
            p = _train_params(p, obj) if smooth else p
            return scenario_metrics(p, d, settings, obj, spec.checkpoint)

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


# --------------------------------------------------------------------------------------------
# The two searches


def _schedule(spec: TuneSpec):
    lr, n = spec.learning_rate, spec.iterations
    if spec.schedule == "constant":
        return optax.constant_schedule(lr)
    if spec.schedule == "cosine":
        return optax.cosine_decay_schedule(lr, n, alpha=0.05)
    return optax.exponential_decay(lr, n, 0.05)


def optimizer(spec: TuneSpec) -> optax.GradientTransformation:
    """Gradient clipping then Adam with the spec's schedule."""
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


def gain_values(gm: GainMap, params: LoopParams) -> dict[str, float]:
    return {n: float(_gain(params, n)) for n in gm.names}


def tune(spec: TuneSpec, params: LoopParams, scenario: Scenario, settings: SimSettings,
         progress: bool = True, log: Callable[[str], None] | None = None,
         sets: dict | None = None, tuner: Tuner | None = None,
         norm: dict | None = None, long_run_s: float | None = None) -> TuneResult:  # fmt: skip
    """Tune ``spec.gains`` from the gains in ``params`` (module docstring).

    ``sets`` (optional): pre-drawn ``{"train", "validation", "test"}`` draws (default: drawn from
    ``spec.seed``); ``tuner`` a ``Tuner`` to reuse (same spec, settings and base); ``norm`` the
    objective's ``ise0``/``effort0`` (default: the initial gains' training means; pass one law's
    to give several laws the same objective). ``history["z"]`` holds the gains' ``z`` at every
    validation. A run that cannot fit in memory is refused before anything is drawn
    (``check_tune_size``); one projected, after its first iterations, to take longer than
    ``long_run_s`` (default ``limits.LONG_RUN_S``) says how long in a ``UserWarning``."""
    t0 = time.perf_counter()
    check_tune_size(spec, params, scenario, settings, () if sets is not None else tuple(SET_TAGS))
    gm = spec.gains
    gm.check(params)
    z0 = gm.inverse(params)
    tuner = Tuner(spec, params, scenario, settings) if tuner is None else tuner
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


# --------------------------------------------------------------------------------------------
# Configuration files

_TUNE_KEYS = ("seed", "minibatch_seed", "gains", "iterations", "batch", "learning_rate",
              "schedule", "clip_norm", "eval_every", "aggregate", "cvar_alpha", "checkpoint",
              "chunk", "margin", "sets", "box", "objective", "scenarios", "random_search")  # fmt: skip
_SET_KEYS = ("train", "validation", "test")
_RANDOM_KEYS = ("seeds", "budget_factor")


def parse_tune_config(raw: dict):
    """Split a tuning configuration into the base ``Config`` (every section but ``[tune]``:
    a complete simulate configuration, whose gains are where tuning starts) and a
    ``TuneSpec``::

        [tune]
        gains = ["k1", "k2", "L1", "M1", "L2", "M2", "theta", "l_o", "k_o"]
        seed = 0                  # the scenario sets (and the minibatch order)
        iterations = 100
        batch = 16                # scenarios per gradient step
        learning_rate = 0.1       # Adam on the unconstrained z
        schedule = "cosine"       # constant | cosine | exponential
        clip_norm = 1.0
        eval_every = 5            # validation every n steps; the best validation gains win
        aggregate = "mean"        # or "cvar" (mean of the worst cvar_alpha fraction)
        [tune.sets]
        train = 64
        validation = 32
        test = 128
        [tune.box]                # (low, high) per tuned gain; default [x0/10, 10 x0]
        k1 = [10.0, 3000.0]
        [tune.objective]          # tune.Objective
        effort = 0.1
        [tune.scenarios]          # scenarios.distribution_from_table
        ...
        [tune.random_search]      # used by experiments: seeds and budget multiple
        seeds = [0, 1, 2]

    Returns ``(config, spec, extras)`` with ``extras`` the ``random_search`` table.
    """
    from piezojax.config.common import ConfigError, integer, number
    from piezojax.config.simulation import split_config
    from piezojax.studies.scenarios import distribution_from_table

    config, tt = split_config(raw, "tune", _TUNE_KEYS, "a tuning config")
    dist = distribution_from_table(tt.get("scenarios", {}), "tune.scenarios")
    kind = config.params.controller.kind
    names = tt.get("gains", [*OBSERVER_GAINS, *LAW_GAINS[kind]])
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise ConfigError(f"'tune.gains' must be a list of gain names, got {names!r}")
    for n in names:
        if n not in ORDER:
            raise ConfigError(f"'tune.gains': unknown gain {n!r}; tunable: {', '.join(ORDER)}")
        if n not in OBSERVER_GAINS and n not in LAW_GAINS[kind]:
            raise ConfigError(
                f"'tune.gains': {n} is not read by the {kind} law (it reads "
                f"{', '.join(LAW_GAINS[kind])} and the observer's theta, l_o, k_o)"
            )
    box_t = dict(tt.get("box", {}))
    for k in box_t:
        if k not in names:
            raise ConfigError(f"'tune.box.{k}': {k} is not in tune.gains")
    box = []
    for n in names:
        x0 = float(_gain(config.params, n))
        b = box_t.get(n, [x0 / 10.0, x0 * 10.0])
        if not (
            isinstance(b, list) and len(b) == 2 and all(isinstance(v, (int, float)) for v in b)
        ):
            raise ConfigError(f"'tune.box.{n}' must be a [low, high] pair, got {b!r}")
        box.append((float(b[0]), float(b[1])))
    sets = dict(tt.get("sets", {}))
    for k in sets:
        if k not in _SET_KEYS:
            raise ConfigError(f"unknown key 'tune.sets.{k}'; allowed: {', '.join(_SET_KEYS)}")
        integer("tune.sets", k, sets[k], 1)
    for k, low in (("seed", 0), ("minibatch_seed", 0), ("iterations", 1), ("batch", 1),
                   ("eval_every", 1), ("chunk", 1)):  # fmt: skip
        if k in tt:
            integer("tune", k, tt[k], low)
    ob = dict(tt.get("objective", {}))
    fields = {f.name for f in dataclasses.fields(Objective)}
    for k in ob:
        if k not in fields:
            raise ConfigError(
                f"unknown key 'tune.objective.{k}'; allowed: {', '.join(sorted(fields))}"
            )
    rs = dict(tt.get("random_search", {}))
    for k in rs:
        if k not in _RANDOM_KEYS:
            raise ConfigError(
                f"unknown key 'tune.random_search.{k}'; allowed: {', '.join(_RANDOM_KEYS)}"
            )
    # seeds of NumPy generators (>= 0), and the random budget as a multiple of the gradient
    # run's simulations (> 0: a zero budget compares with nothing)
    if "seeds" in rs:
        seeds = rs["seeds"]
        if not isinstance(seeds, list) or not seeds:
            raise ConfigError(f"'tune.random_search.seeds' must be a non-empty list of integers "
                              f">= 0, got {seeds!r}")  # fmt: skip
        for v in seeds:
            integer("tune.random_search", "seeds", v, 0)
    if "budget_factor" in rs:
        number("tune.random_search", "budget_factor", rs["budget_factor"], positive=True)
    try:
        gm = GainMap(tuple(names), tuple(box), e0_bound(dist, config.params, config.scenario),
                     float(tt.get("margin", 1e-3)))  # fmt: skip
        objective = Objective(**{k: float(v) for k, v in ob.items()})
        opts = {k: tt[k] for k in ("seed", "minibatch_seed", "iterations", "batch",
                                   "learning_rate", "schedule", "clip_norm", "eval_every",
                                   "aggregate", "cvar_alpha", "checkpoint", "chunk") if k in tt}  # fmt: skip
        spec = TuneSpec(gains=gm, distribution=dist, objective=objective,
                        n_train=sets.get("train", 64), n_validation=sets.get("validation", 32),
                        n_test=sets.get("test", 128), **opts)  # fmt: skip
        gm.check(config.params)
        gm.inverse(config.params)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"[tune]: {err}") from None
    try:
        check_tune_size(spec, config.params, config.scenario, config.settings)
    except limits.TooLarge as err:
        raise ConfigError(str(err)) from None
    return config, spec, rs


def load_tune_config(path):
    """``parse_tune_config`` of a TOML file (``ConfigError`` on anything wrong)."""
    from piezojax.config.common import read_toml

    return parse_tune_config(read_toml(path))


def tuned_config(raw: dict, params: LoopParams, gains: dict[str, float]) -> dict:
    """The simulate configuration of ``raw`` (its ``[tune]`` dropped) with the observer of
    ``params`` written as ``theta l_o k_o`` (``K3`` dropped: it named the old $k_o$) and the
    tuned controller ``gains`` written into ``[controller]``."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in raw.items() if k != "tune"}
    obs = {k: v for k, v in out.get("observer", {}).items() if k != "K3"}
    obs.update({n: float(getattr(params.observer, n)) for n in OBSERVER_GAINS})
    ctl = dict(out.get("controller", {}))
    ctl.update({n: float(v) for n, v in gains.items() if n not in OBSERVER_GAINS})
    out["observer"], out["controller"] = obs, ctl
    return out
