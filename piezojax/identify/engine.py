r"""Output-error identification of any state-space model from input/output records.

A :class:`Model` is a vector field $x' = F_\theta(x, w)$ with $w = (u, u')$ the input and its
derivative at the solver's stage times, an output map $y = g_\theta(x)$, an initial state built
from parameters, a default parameter spec and a stated gauge. The engine here knows nothing else
about it (``piezojax.id_models`` holds the three instances of the project).

The loss is the output error of the free-run simulation (no observer, no one-step-ahead
prediction), summed over one or several records of possibly different lengths (padded and
masked, simulated in one ``vmap``):

$$ \text{cost}(\theta) = \tfrac12 \sum_{r,k} m_{rk}\,\big(\hat y_{rk}(\theta) - y_{rk}\big)^2
   / (n\,s_y^2), $$

$m_{rk} \in \{0, 1\}$ excluding a warm-up segment and padding, $n = \sum m$, $s_y$ the standard
deviation of the measured output (so $\sqrt{2\,\text{cost}}$ is the NRMSE).

Parameters (:class:`ParamSpec`) are free or fixed, with bounds, and are optimised in an
unconstrained, scaled coordinate $z$ (dynamax's ``to_unconstrained``): $x = l + (u - l)\,
\sigma(z)$ with both bounds, $x = l + r e^{z}$ with a lower bound only ($r = x_0 - l$, so that a
parameter's relative change is what $z$ measures, and $A = 5\cdot10^4$ beside $c = 10$ is as well
conditioned as two numbers of the same size), $x = u - r e^{z}$ with an upper bound only, and
$x = x_0 + s z$ without bounds ($s$ = ``scale``, default $|x_0|$). Initial-state parameters
(``Model.initial_names``) take one value per record.

Optimisation: ``warm_start_steps`` of Adam (optax) on the cost, then Levenberg–Marquardt on the
residual vector with the exact forward-mode Jacobian (``jax.jacfwd`` through the ``lax.scan``),
Marquardt's diagonal scaling and accept/reject damping; several starts (the guess, then random
perturbations of $z$) run side by side in one ``vmap``-ed, compiled call. The best start is
kept. At the optimum the Jacobian with respect to the physical parameters gives the standard
errors $\sqrt{\operatorname{diag}(\hat\sigma^2 (J^\top J)^{-1})}$, $\hat\sigma^2 = \text{SSR}/(n -
p)$ (valid for white output noise; band-limited noise makes them optimistic), the correlation
matrix, and the singular values of the relatively scaled Jacobian $J\,\operatorname{diag}(|x|)$;
near-collinear parameters and near-null directions (a gauge left free) are warned about.

A fit has converged (``FitResult.converged``) only where LM stopped by one of its criteria and
the loss, the rmse, the Jacobian and the error bars at the optimum are finite; otherwise
``message`` says what failed, where (the start, the parameters, the first sample whose simulated
output is not finite) and what to try. A record whose output's sum of squares overflows float64
is refused before fitting (:class:`FitError`).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import lax

from piezojax.sim.integrate import Tableau, rk_step, tableau

inf = math.inf

#: How the input is known between samples (a property of the model and its data).
INPUT_SAMPLINGS = ("zoh", "linear", "fourier")


class FitError(ValueError):
    """A fit that cannot be set up (bad spec, bad records); the message names the culprit."""


# --------------------------------------------------------------------------------------------
# Models and parameter specs


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """One parameter: initial guess ``value``, bounds ``[lower, upper]`` (``±inf`` for none),
    ``fixed`` (held at ``value``) and ``scale`` (the step of an unbounded parameter's
    unconstrained coordinate; default $|$value$|$, or 1 at 0)."""

    name: str
    value: float
    lower: float = -inf
    upper: float = inf
    fixed: bool = False
    scale: float | None = None

    def check(self) -> None:
        """Raise :class:`FitError` on bounds that exclude the guess or are not ordered."""
        v, lo, hi = self.value, self.lower, self.upper
        if not all(isinstance(x, (int, float)) for x in (v, lo, hi)) or not math.isfinite(v):
            raise FitError(f"parameter '{self.name}': value and bounds must be numbers, got "
                           f"value={v!r}, lower={lo!r}, upper={hi!r}")  # fmt: skip
        if math.isnan(lo) or math.isnan(hi) or lo >= hi:
            raise FitError(f"parameter '{self.name}': bounds [{lo}, {hi}] must have lower < upper")
        if self.fixed:
            if not lo <= v <= hi:
                raise FitError(f"parameter '{self.name}': fixed value {v} outside its bounds "
                               f"[{lo}, {hi}]")  # fmt: skip
        elif not lo < v < hi:
            raise FitError(f"parameter '{self.name}': initial guess {v} is not strictly inside its "
                           f"bounds [{lo}, {hi}]")  # fmt: skip
        if self.scale is not None and not (math.isfinite(self.scale) and self.scale > 0):
            raise FitError(f"parameter '{self.name}': scale must be > 0, got {self.scale}")

    def to_unconstrained(self, x):
        """$z$ of a physical value $x$ (NumPy or JAX)."""
        lo, hi, x0 = self.lower, self.upper, self.value
        xp = jnp if isinstance(x, jax.Array) else np
        if math.isfinite(lo) and math.isfinite(hi):
            q = (x - lo) / (hi - lo)
            return xp.log(q) - xp.log1p(-q)
        if math.isfinite(lo):
            return xp.log((x - lo) / (x0 - lo))
        if math.isfinite(hi):
            return xp.log((hi - x) / (hi - x0))
        return (x - x0) / self._scale()

    def from_unconstrained(self, z):
        """The physical value of $z$ (JAX)."""
        lo, hi, x0 = self.lower, self.upper, self.value
        if math.isfinite(lo) and math.isfinite(hi):
            return lo + (hi - lo) * jax.nn.sigmoid(z)
        if math.isfinite(lo):
            return lo + (x0 - lo) * jnp.exp(z)
        if math.isfinite(hi):
            return hi - (hi - x0) * jnp.exp(z)
        return x0 + self._scale() * z

    def _scale(self) -> float:
        if self.scale is not None:
            return float(self.scale)
        return abs(self.value) if self.value != 0 else 1.0


@dataclasses.dataclass(frozen=True)
class Model:
    """A model the engine can fit (hashable; not a pytree: it holds functions, not data).

    ``vector_field(p, x, w) -> dx`` with ``p`` a dict of scalar parameters, ``x`` a tuple of
    states and ``w = (u, du)`` the input and its time derivative at one stage time;
    ``initial_state(p) -> x``; ``output(p, x) -> y``. ``param_names`` lists every parameter
    (``initial_names`` among them: one value per record); ``defaults`` is the spec used where a
    configuration says nothing; ``input_sampling`` one of ``INPUT_SAMPLINGS``; ``gauge`` says
    which normalisation makes the parameters unique; ``physical`` (optional) maps the fitted
    parameters to physical ones for reports (no error bars).
    """

    name: str
    param_names: tuple[str, ...]
    initial_names: tuple[str, ...]
    state_names: tuple[str, ...]
    vector_field: Callable[[dict, tuple, tuple], tuple]
    initial_state: Callable[[dict], tuple]
    output: Callable[[dict, tuple], Any]
    input_name: str
    output_name: str
    input_unit: str
    output_unit: str
    input_sampling: str
    defaults: tuple[ParamSpec, ...]
    gauge: str
    #: optional map from the fitted (scalar) parameters to the physical ones, for reports
    physical: Callable[[dict], dict] | None = None

    def default_specs(self) -> dict[str, ParamSpec]:
        return {s.name: s for s in self.defaults}


# --------------------------------------------------------------------------------------------
# Records and the input at the stage times


@dataclasses.dataclass(frozen=True)
class Record:
    """One input/output record on a uniform time base: ``t`` [s], input ``u``, output ``y``
    (``None`` for prediction only); 1-D NumPy arrays of equal length."""

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray | None = None
    name: str = "record"

    @property
    def dt(self) -> float:
        return float(np.median(np.diff(self.t)))

    def window(self, t_start: float = -inf, t_end: float = inf) -> Record:
        """The samples with ``t_start <= t < t_end``."""
        keep = (self.t >= t_start) & (self.t < t_end)
        y = None if self.y is None else self.y[keep]
        return Record(self.t[keep], self.u[keep], y, self.name)


def _sample_nodes(tab: Tableau, substeps: int) -> np.ndarray:
    """Fractions $(s + c_i)/S$ of a sample interval at which the input is needed, (S, stages)."""
    return (np.arange(substeps)[:, None] + np.asarray(tab.c)[None, :]) / substeps


def stage_inputs(
    u: np.ndarray, dt: float, sampling: str, tab: Tableau, substeps: int
) -> tuple[np.ndarray, np.ndarray]:
    r"""The input and its derivative at every stage time of every sub-step, each of shape
    ``(N - 1, substeps, stages)``, from ``N`` samples of $u$ with step $\Delta t$.

    ``zoh``: $u$ held, $u' = 0$. ``linear``: $u$ linear between samples, $u'$ the slope.
    ``fourier``: the periodic band-limited interpolation (FFT zero padding; the record must be
    a whole number of periods, as the benchmark's multisine is), its exact derivative; needs a
    tableau with nodes in $\{0, 1/2, 1\}$ (``rk4``, ``euler``).
    """
    u = np.asarray(u, dtype=float)
    tau = _sample_nodes(tab, substeps)  # (S, stages)
    if sampling == "zoh":
        us = np.broadcast_to(u[:-1, None, None], (u.size - 1, *tau.shape))
        return np.array(us), np.zeros_like(us)
    if sampling == "linear":
        slope = np.diff(u) / dt
        return u[:-1, None, None] + slope[:, None, None] * dt * tau, np.broadcast_to(
            slope[:, None, None], (u.size - 1, *tau.shape)
        ).copy()
    if sampling == "fourier":
        L = 2 * substeps
        idx = tau * L
        if not np.allclose(idx, np.round(idx)):
            raise FitError(f"fourier input sampling needs an integrator with stage nodes in "
                           f"{{0, 1/2, 1}} (rk4, euler), not {tab.name}")  # fmt: skip
        n = u.size
        spec = np.fft.rfft(u)
        if n % 2 == 0:
            spec[-1] = 0.0  # the Nyquist bin has no defined phase: drop it
        omega = 2 * np.pi * np.fft.rfftfreq(n, dt)
        fine = np.fft.irfft(spec, n * L) * L
        dfine = np.fft.irfft(spec * 1j * omega, n * L) * L
        k = np.arange(n - 1)[:, None, None] * L + np.round(idx).astype(int)[None]
        return fine[k], dfine[k]
    raise FitError(f"input sampling must be one of {INPUT_SAMPLINGS}, got {sampling!r}")


def simulate_record(
    model: Model,
    p: Mapping[str, Any],
    stage_u: jax.Array,
    stage_du: jax.Array,
    dt: Any,
    tab: Tableau,
    substeps: int,
) -> jax.Array:
    """Free-run the model over one record: the output at every sample, shape ``(N,)``.

    ``stage_u``, ``stage_du`` as from :func:`stage_inputs`; $x(t_0)$ = ``initial_state(p)``;
    each sample interval is ``substeps`` explicit RK steps of ``dt / substeps``.
    """
    h = dt / substeps
    x0 = tuple(jnp.asarray(x) for x in model.initial_state(p))

    def field(x, w):
        return tuple(model.vector_field(p, x, w)), None

    def sub(x, w):
        return rk_step(field, x, h, w, tab)[0], None

    def sample(x, w):
        x, _ = lax.scan(sub, x, w)
        return x, model.output(p, x)

    _, ys = lax.scan(sample, x0, (stage_u, stage_du))
    return jnp.concatenate([jnp.asarray(model.output(p, x0))[None], ys])


def predict(
    model: Model,
    params: Mapping[str, Any],
    record: Record,
    *,
    method: str = "rk4",
    substeps: int = 1,
    sampling: str | None = None,
) -> np.ndarray:
    """The model's free-run output on ``record``'s input with scalar ``params`` (all names)."""
    tab = tableau(method)
    su, sdu = stage_inputs(record.u, record.dt, sampling or model.input_sampling, tab, substeps)
    p = {n: jnp.asarray(float(np.ravel(params[n])[0])) for n in model.param_names}
    sim = jax.jit(lambda p, a, b: simulate_record(model, p, a, b, record.dt, tab, substeps))
    return np.asarray(sim(p, jnp.asarray(su), jnp.asarray(sdu)))


# --------------------------------------------------------------------------------------------
# The problem: records, masks, free parameters


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """Optimiser and simulation settings of a fit (all hashable)."""

    method: str = "rk4"
    substeps: int = 1
    sampling: str | None = None  # default: the model's
    warmup: float = 0.0  # s excluded from the loss at the start of each record
    warm_start_steps: int = 200
    learning_rate: float = 0.02
    max_iterations: int = 100
    starts: int = 4
    spread: float = 0.3  # std of the random perturbation of z for starts 2..
    seed: int = 0
    ftol: float = 1e-10
    xtol: float = 1e-10
    gtol: float = 1e-12
    correlation_warning: float = 0.99
    progress: bool = True
    chunk: int = 20  # Adam steps per compiled call (between progress updates)


class _Problem:
    """Everything static about one fit, and the compiled residual (internal)."""

    def __init__(self, model, specs, records, opts: FitOptions):
        self.model, self.specs, self.opts = model, specs, opts
        self.tab = tableau(opts.method)
        sampling = opts.sampling or model.input_sampling
        R = len(records)
        n_max = max(r.t.size for r in records)
        su, sdu, ys, masks, dts = [], [], [], [], []
        for r in records:
            a, b = stage_inputs(r.u, r.dt, sampling, self.tab, opts.substeps)
            pad = n_max - r.t.size
            su.append(np.pad(a, ((0, pad), (0, 0), (0, 0)), mode="edge"))
            sdu.append(np.pad(b, ((0, pad), (0, 0), (0, 0)), mode="edge"))
            ys.append(np.pad(r.y, (0, pad)))
            m = (r.t - r.t[0]) >= opts.warmup
            masks.append(np.pad(m.astype(float), (0, pad)))
            dts.append(r.dt)
        self.names = [r.name for r in records]
        self.times = [r.t for r in records]
        self.mask = np.stack(masks)
        self.n = int(self.mask.sum())
        for r in records:
            # The loss, the rmse and the error bars are sums of squared outputs: where those
            # overflow float64 nothing can be fitted, so the record is refused here rather than
            # fitted to a loss of inf (or of 0, with a scale of inf).
            bad = np.nonzero(~np.isfinite(r.y))[0]
            if bad.size:
                raise FitError(f"record '{r.name}': output sample {int(bad[0])} is "
                               f"{r.y[bad[0]]}, not a finite number")  # fmt: skip
            peak = float(np.max(np.abs(r.y))) if r.y.size else 0.0
            if not math.isfinite(peak * peak * r.y.size):
                raise FitError(f"record '{r.name}': the output reaches {peak:.3g} "
                               f"{model.output_unit}, so its sum of squares (the loss, rmse and "
                               "error bars) overflows float64; give the output column in a "
                               "larger unit (data.output_unit) or rescale it")  # fmt: skip
        yv = np.concatenate([r.y[(r.t - r.t[0]) >= opts.warmup] for r in records])
        self.y_scale = float(np.std(yv)) or 1.0
        self.free = [n for n in model.param_names if not specs[n].fixed]
        self.sizes = [R if n in model.initial_names else 1 for n in self.free]
        self.p_count = int(sum(self.sizes))
        if self.n <= self.p_count:
            raise FitError(f"too few samples in the loss ({self.n}) for {self.p_count} free "
                           "parameters: lengthen the records or shorten the warm-up")  # fmt: skip
        self.R = R
        self.data = dict(
            su=jnp.asarray(np.stack(su)), sdu=jnp.asarray(np.stack(sdu)),
            y=jnp.asarray(np.stack(ys)), mask=jnp.asarray(self.mask), dt=jnp.asarray(dts),
        )  # fmt: skip

    # -- parameter vectors ------------------------------------------------------------------
    def _split(self, v):
        out, i = {}, 0
        for n, s in zip(self.free, self.sizes, strict=True):
            out[n] = v[i : i + s]
            i += s
        return out

    def params_from_physical(self, x):
        """All parameters as a dict of arrays of shape (R,) from the flat free vector ``x``."""
        free = self._split(x)
        p = {}
        for n in self.model.param_names:
            if n in free:
                p[n] = jnp.broadcast_to(free[n], (self.R,))
            else:
                p[n] = jnp.full((self.R,), self.specs[n].value)
        return p

    def physical(self, z):
        parts = self._split(z)
        return jnp.concatenate([self.specs[n].from_unconstrained(parts[n]) for n in self.free])

    def unconstrained(self, x: np.ndarray) -> np.ndarray:
        parts = self._split(np.asarray(x, dtype=float))
        return np.concatenate([self.specs[n].to_unconstrained(parts[n]) for n in self.free])

    def initial_physical(self) -> np.ndarray:
        return np.concatenate(
            [np.full(s, self.specs[n].value) for n, s in zip(self.free, self.sizes, strict=True)]
        )

    # -- simulation and residuals -----------------------------------------------------------
    def simulate(self, x):
        """Outputs (R, N_max) for the flat physical free vector ``x``."""
        p = self.params_from_physical(x)
        d = self.data
        sim = jax.vmap(
            lambda p, a, b, dt: simulate_record(
                self.model, p, a, b, dt, self.tab, self.opts.substeps
            )
        )
        return sim(p, d["su"], d["sdu"], d["dt"])

    def error(self, x):
        """Masked output error (R·N_max,) in output units."""
        d = self.data
        e = self.simulate(x) - d["y"]
        return jnp.where(d["mask"] > 0, e, 0.0).ravel()

    def residual(self, z):
        """Scaled residual: $\\sqrt{2\\,\\text{cost}}$ is its norm."""
        return self.error(self.physical(z)) / (self.y_scale * math.sqrt(self.n))


# --------------------------------------------------------------------------------------------
# The result


@dataclasses.dataclass(frozen=True)
class FitResult:
    """What a fit found. ``params``: every parameter (initial-state ones as lists, one value per
    record); ``std_errors``: free parameters only (``None`` for fixed ones); ``correlation``
    over ``free_names`` (initial states of several records are suffixed ``[r]``)."""

    model: str
    gauge: str
    params: dict[str, Any]
    fixed: tuple[str, ...]
    free_names: tuple[str, ...]
    std_errors: dict[str, Any]
    correlation: np.ndarray
    singular_values: np.ndarray
    condition_number: float
    rmse: float
    nrmse: float
    cost: float
    iterations: int  # LM iterations of the best start (until it stopped)
    warm_start_steps: int
    converged: bool
    message: str
    wall_time_s: float
    n_samples: int
    start_costs: np.ndarray
    warnings: tuple[str, ...]
    near_null: str

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["correlation"] = np.asarray(self.correlation).tolist()
        d["singular_values"] = np.asarray(self.singular_values).tolist()
        d["start_costs"] = np.asarray(self.start_costs).tolist()
        d["fixed"] = list(self.fixed)
        d["free_names"] = list(self.free_names)
        d["warnings"] = list(self.warnings)
        return d

    def scalar_params(self, record: int = 0) -> dict[str, float]:
        """Every parameter as a float (initial states: those of ``record``)."""
        return {k: float(v[record]) if isinstance(v, list) else float(v)
                for k, v in self.params.items()}  # fmt: skip


def _status_message(code: int) -> str:
    return {
        0: "did not converge",
        1: "converged: relative decrease of the cost below ftol",
        2: "converged: step below xtol",
        3: "converged: gradient below gtol",
        4: "stopped: no decrease of the cost possible (damping at its limit)",
    }[code]


# --------------------------------------------------------------------------------------------
# The engine


def fit(
    model: Model,
    records: Sequence[Record],
    specs: Mapping[str, ParamSpec] | None = None,
    options: FitOptions = FitOptions(),
    starts: np.ndarray | None = None,
) -> FitResult:
    """Fit ``model`` to ``records`` by output error (module docstring).

    ``specs`` overrides the model's defaults by name (unknown names raise). ``starts``: optional
    explicit initial guesses, shape (K, p) in physical units over the free parameters (in
    ``model.param_names`` order, initial states repeated per record); default: the specs'
    values, then ``options.starts - 1`` random perturbations of the unconstrained coordinates.
    Warns (``UserWarning``) on non-convergence and on near-collinear parameters.
    """
    t_start = time.perf_counter()
    all_specs = model.default_specs()
    for name, s in (specs or {}).items():
        if name not in all_specs:
            raise FitError(f"unknown parameter '{name}' for model '{model.name}'; its parameters "
                           f"are {', '.join(model.param_names)}")  # fmt: skip
        all_specs[name] = s
    for s in all_specs.values():
        s.check()
    if not records:
        raise FitError("no records to fit")
    for r in records:
        if r.y is None:
            raise FitError(f"record '{r.name}' has no output to fit")
    opts = options
    prob = _Problem(model, all_specs, list(records), opts)
    if prob.p_count == 0:
        raise FitError("every parameter is fixed: nothing to fit")

    # -- starting points (unconstrained) ------------------------------------------------------
    x_init = prob.initial_physical()
    if starts is not None:
        x_starts = np.atleast_2d(np.asarray(starts, dtype=float))
        if x_starts.shape[1] != prob.p_count:
            raise FitError(f"starts must have {prob.p_count} columns, got {x_starts.shape[1]}")
        z_starts = np.stack([prob.unconstrained(x) for x in x_starts])
        if not np.all(np.isfinite(z_starts)):
            raise FitError("a start lies outside the parameter bounds")
    else:
        z0 = prob.unconstrained(x_init)
        rng = np.random.default_rng(opts.seed)
        K = max(1, opts.starts)
        z_starts = (
            z0 + opts.spread * rng.standard_normal((K, z0.size)) * (np.arange(K) > 0)[:, None]
        )
    Z = jnp.asarray(z_starts)
    K = Z.shape[0]

    def cost_fn(z):
        r = prob.residual(z)
        return 0.5 * jnp.sum(r * r)

    bar = _progress(opts, K)
    # Forward mode: p tangents through the scan are far cheaper on CPU than reverse mode's
    # stored trajectory for the p <= ~30 parameters of these models (jax-ml/jax#26145).
    res_and_jac = jax.jacfwd(lambda z: (prob.residual(z), prob.residual(z)), has_aux=True)

    def value_and_grad(z):
        J, r = res_and_jac(z)
        return 0.5 * jnp.sum(r * r), J.T @ r

    # -- Adam warm start ----------------------------------------------------------------------
    steps_done = 0
    costs = jax.jit(jax.vmap(cost_fn))(Z)
    if opts.warm_start_steps > 0:
        opt = optax.adam(opts.learning_rate)

        def adam_chunk(z, state, best_z, best_c):
            def one(carry, _):
                z, state, best_z, best_c = carry
                c, g = value_and_grad(z)
                ok = jnp.isfinite(c) & jnp.all(jnp.isfinite(g))
                better = ok & (c < best_c)
                best_z = jnp.where(better, z, best_z)
                best_c = jnp.where(better, c, best_c)
                upd, new_state = opt.update(jnp.where(ok, g, 0.0), state, z)
                z = jnp.where(ok, optax.apply_updates(z, upd), best_z)
                return (z, new_state, best_z, best_c), None

            return lax.scan(one, (z, state, best_z, best_c), None, length=opts.chunk)[0]

        chunk = jax.jit(jax.vmap(adam_chunk))
        state = jax.vmap(opt.init)(Z)
        best_z, best_c = Z, jnp.where(jnp.isfinite(costs), costs, jnp.inf)
        z = Z
        while steps_done < opts.warm_start_steps:
            z, state, best_z, best_c = chunk(z, state, best_z, best_c)
            steps_done += opts.chunk
            bar.update(opts.chunk)
            bar.set_postfix_str(f"adam, best cost {float(jnp.min(best_c)):.3e}")
        final_c = jax.jit(jax.vmap(cost_fn))(z)
        better = jnp.isfinite(final_c) & (final_c < best_c)
        Z = jnp.where(better[:, None], z, best_z)
        costs = jnp.where(better, final_c, best_c)

    # -- Levenberg–Marquardt ------------------------------------------------------------------

    def lm_step(z, cost, lam, status, its):
        J, r = res_and_jac(z)
        g = J.T @ r
        H = J.T @ J
        d = jnp.maximum(jnp.diag(H), 1e-12 * jnp.max(jnp.diag(H)))
        step = -jnp.linalg.solve(H + lam * jnp.diag(d), g)
        z_new = z + step
        r_new = prob.residual(z_new)
        c_new = 0.5 * jnp.sum(r_new * r_new)
        accept = jnp.isfinite(c_new) & (c_new < cost)
        rel = (cost - c_new) / jnp.maximum(cost, 1e-300)
        small_step = jnp.linalg.norm(step) <= opts.xtol * (jnp.linalg.norm(z) + opts.xtol)
        new_status = jnp.where(
            accept & (rel <= opts.ftol),
            1,
            jnp.where(
                small_step,
                2,
                jnp.where(jnp.max(jnp.abs(g)) <= opts.gtol, 3, jnp.where(lam > 1e12, 4, 0)),
            ),
        )
        running = status == 0
        z = jnp.where(running & accept, z_new, z)
        cost = jnp.where(running & accept, c_new, cost)
        lam = jnp.where(accept, jnp.maximum(lam / 3.0, 1e-12), lam * 4.0)
        status = jnp.where(running, new_status, status)
        return z, cost, lam, status, its + running

    lm = jax.jit(jax.vmap(lm_step))
    costs = jnp.where(jnp.isfinite(costs), costs, jnp.inf)
    lam = jnp.full((K,), 1e-3)
    status = jnp.zeros((K,), dtype=int)
    its = jnp.zeros((K,), dtype=int)  # LM iterations of each start until it stopped
    iterations = 0
    # no start with a finite loss: LM could only raise its damping (nothing to iterate on)
    lm_iterations = opts.max_iterations if bool(jnp.any(jnp.isfinite(costs))) else 0
    for _ in range(lm_iterations):
        Z, costs, lam, status, its = lm(Z, costs, lam, status, its)
        iterations += 1
        bar.update(1)
        bar.set_postfix_str(f"LM, best cost {float(jnp.min(costs)):.3e}")
        if bool(jnp.all(status > 0)):
            break
    bar.close()

    # -- the best start and its statistics ----------------------------------------------------
    # A fit has converged only where the optimiser stopped by one of its criteria AND the loss,
    # the rmse, the Jacobian and the error bars at the optimum are all finite numbers: a loss of
    # inf or nan stops LM's damping at its limit (status 4) without any step taken, which is not
    # convergence. Infinite error bars of a rank-deficient Jacobian (a gauge or a parameter the
    # data do not determine, warned about below) are a verdict on the minimum, not a failure to
    # reach it, and do not count against convergence.
    costs_np = np.asarray(costs)
    finite = np.isfinite(costs_np)
    best = int(np.argmin(np.where(finite, costs_np, np.inf)))
    code = int(status[best])
    iterations = int(its[best])
    z_best = Z[best]
    x_best = np.asarray(prob.physical(z_best))
    failure = None
    if not finite.any():
        failure = _nonfinite_loss(prob, z_starts)
        stats = _no_statistics(prob, x_best.size, failure)
    else:
        stats = _statistics(prob, x_best, opts)
        failure = stats.get("failure")
    msgs = list(stats.pop("warnings"))
    e = np.asarray(prob.error(jnp.asarray(x_best)))
    with np.errstate(over="ignore", invalid="ignore"):
        rmse = float(np.sqrt(np.sum(e * e) / prob.n))
    if failure is None and not math.isfinite(rmse):
        where = _first_nonfinite(prob, x_best)
        why = ("the squared residuals overflow float64" if where is None
               else f"the simulated output is not finite from {where}")  # fmt: skip
        failure = f"the rmse at the optimum is {rmse} ({why}); {_ADVICE}"
    if failure is not None:
        msg = f"the fit did not converge: {failure}"
        message = msg
    elif code == 0:
        msg = (f"the fit did not converge in {iterations} Levenberg-Marquardt iterations "
               f"(cost {costs_np[best]:.4g}); raise optimizer.max_iterations or improve the "
               "initial guess")  # fmt: skip
        message = msg
    else:
        msg, message = None, _status_message(code)
    if msg is not None:
        warnings.warn(msg, stacklevel=2)
        msgs.insert(0, msg)
    for m in stats["collinear"]:
        warnings.warn(m, stacklevel=2)
    msgs += stats.pop("collinear")
    params = _params_dict(prob, x_best)
    return FitResult(
        model=model.name,
        gauge=model.gauge,
        params=params,
        fixed=tuple(n for n in model.param_names if all_specs[n].fixed),
        free_names=tuple(stats["names"]),
        std_errors=stats["std_errors"],
        correlation=stats["correlation"],
        singular_values=stats["singular_values"],
        condition_number=stats["condition_number"],
        rmse=rmse,
        nrmse=rmse / prob.y_scale,
        cost=float(costs_np[best]),
        iterations=iterations,
        warm_start_steps=steps_done,
        converged=code > 0 and failure is None,
        message=message,
        wall_time_s=time.perf_counter() - t_start,
        n_samples=prob.n,
        start_costs=costs_np,
        warnings=tuple(msgs),
        near_null=stats["near_null"],
    )


def _progress(opts: FitOptions, K: int):
    from tqdm.auto import tqdm

    total = int(math.ceil(opts.warm_start_steps / opts.chunk) * opts.chunk) + opts.max_iterations
    return tqdm(total=total, desc=f"fit ({K} starts)", disable=not opts.progress, file=sys.stderr,
                leave=False)  # fmt: skip


def _params_dict(prob: _Problem, x: np.ndarray) -> dict[str, Any]:
    free = {n: np.asarray(v) for n, v in prob._split(np.asarray(x)).items()}
    out: dict[str, Any] = {}
    for n in prob.model.param_names:
        v = free[n] if n in free else np.full(prob.R, prob.specs[n].value)
        if n in prob.model.initial_names:
            out[n] = [float(a) for a in np.broadcast_to(v, (prob.R,))]
        else:
            out[n] = float(np.ravel(v)[0])
    return out


#: What to try when a fit's numbers are not finite (the model overflows on the data).
_ADVICE = ("check the units of the input and output columns (data.input_unit, data.output_unit), "
           "start from an initial guess of the right order of magnitude ([params.NAME] value), "
           "or integrate more finely (model.substeps) if the model is stiff there")  # fmt: skip


def _free_labels(prob: _Problem) -> list[str]:
    names = []
    for n, s in zip(prob.free, prob.sizes, strict=True):
        names += [n] if s == 1 else [f"{n}[{r}]" for r in range(s)]
    return names


def _first_nonfinite(prob: _Problem, x: np.ndarray) -> str | None:
    """Where the simulated output first stops being finite, as ``t = ... s of record '...'``
    (``None`` where it is finite throughout)."""
    y = np.asarray(prob.simulate(jnp.asarray(x)))
    for r, (name, t) in enumerate(zip(prob.names, prob.times, strict=True)):
        bad = np.nonzero(~np.isfinite(y[r, : t.size]))[0]
        if bad.size:
            return f"t = {t[bad[0]]:.6g} s of record '{name}'"
    return None


def _where_nonfinite(prob: _Problem, x: np.ndarray) -> str:
    where = _first_nonfinite(prob, x)
    if where is None:
        return ("the simulated output is finite: the model is not differentiable there, e.g. a "
                "square root or |.|^n at 0 or a parameter at a singular value")  # fmt: skip
    return f"the simulated output is not finite from {where}"


def _nonfinite_loss(prob: _Problem, z_starts: np.ndarray) -> str:
    """Why the loss is not finite at any start: where start 0 (the initial guess) overflows."""
    x0 = np.asarray(prob.physical(jnp.asarray(z_starts[0])))
    guess = ", ".join(f"{n} = {v:.3g}" for n, v in zip(_free_labels(prob), x0, strict=True))
    return (f"the loss is not finite at any of the {len(z_starts)} start(s) (start 0, the "
            f"initial guess {guess}: {_where_nonfinite(prob, x0)}); {_ADVICE}")  # fmt: skip


def _no_statistics(prob: _Problem, p: int, failure: str) -> dict[str, Any]:
    """The statistics of a fit whose error bars cannot be computed: NaN for every free
    parameter (``None`` for fixed ones, as always), and the reason in ``failure``."""
    names = _free_labels(prob)
    std: dict[str, Any] = dict.fromkeys(names, math.nan)
    for n in prob.model.param_names:
        if prob.specs[n].fixed:
            std[n] = None
    return dict(names=names, std_errors=std, correlation=np.full((p, p), np.nan),
                singular_values=np.full(p, np.nan), condition_number=math.inf, near_null="",
                collinear=[], warnings=[], failure=failure)  # fmt: skip


def _statistics(prob: _Problem, x: np.ndarray, opts: FitOptions) -> dict[str, Any]:
    """Standard errors, correlation and relative singular values at the optimum ``x``; where
    one of them cannot be computed in finite numbers, ``_no_statistics`` with the reason
    (``failure``: the parameters whose Jacobian columns are not finite, an overflow, an SVD
    that failed)."""
    names = _free_labels(prob)
    J = np.asarray(jax.jacfwd(prob.error)(jnp.asarray(x)))  # (n_all, p), output units
    e = np.asarray(prob.error(jnp.asarray(x)))
    p = x.size
    bad = [names[i] for i in range(p) if not np.all(np.isfinite(J[:, i]))]
    if bad:
        return _no_statistics(prob, p, f"the Jacobian at the optimum is not finite with respect "
                              f"to {', '.join(bad)} ({_where_nonfinite(prob, x)}); "
                              f"{_ADVICE}")  # fmt: skip
    scale = np.where(np.abs(x) > 0, np.abs(x), 1.0)
    with np.errstate(over="ignore", invalid="ignore"):
        sigma2 = float(e @ e) / max(prob.n - p, 1)
        Js = J * scale[None, :]
    if not math.isfinite(sigma2):
        return _no_statistics(prob, p, "the residual's sum of squares overflows float64 at the "
                              f"optimum (residuals up to {np.max(np.abs(e)):.3g} "
                              f"{prob.model.output_unit}); {_ADVICE}")  # fmt: skip
    bad = [names[i] for i in range(p) if not np.all(np.isfinite(Js[:, i]))]
    if bad:
        sizes = ", ".join(f"{names[i]} = {x[i]:.3g}" for i in range(p) if names[i] in bad)
        return _no_statistics(prob, p, f"the Jacobian scaled by the parameters overflows float64 "
                              f"for {sizes}; {_ADVICE}")  # fmt: skip
    try:
        U, S, Vt = np.linalg.svd(Js, full_matrices=False)
    except np.linalg.LinAlgError as err:
        return _no_statistics(prob, p, f"the singular value decomposition of the Jacobian at the "
                              f"optimum failed ({err}; its entries span "
                              f"{np.min(np.abs(Js[Js != 0]), initial=np.inf):.3g} to "
                              f"{np.max(np.abs(Js)):.3g}); {_ADVICE}")  # fmt: skip
    warns: list[str] = []
    if not np.all(np.isfinite(S)):
        return _no_statistics(prob, p, f"the singular values of the Jacobian at the optimum are "
                              f"not finite; {_ADVICE}")  # fmt: skip
    if not S[0] > 0:
        return _no_statistics(prob, p, "the Jacobian at the optimum is zero: the output does not "
                              "depend on any free parameter there; start elsewhere or fix the "
                              "parameters that have no effect")  # fmt: skip
    tiny = S <= S[0] * 1e-13
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        inv = np.where(tiny, 0.0, 1.0 / np.where(tiny, 1.0, S) ** 2)
        cov_s = (Vt.T * inv) @ Vt * sigma2
        cov = cov_s * scale[:, None] * scale[None, :]
        se = np.sqrt(np.maximum(np.diag(cov), 0.0))
        se = np.where(np.isin(np.arange(p), np.nonzero(tiny)[0]), np.inf, se)
        d = np.sqrt(np.maximum(np.diag(cov_s), 1e-300))
        corr = cov_s / d[:, None] / d[None, :]
    bad = [names[i] for i in range(p) if np.isnan(se[i]) or not np.all(np.isfinite(corr[i]))]
    if bad:
        return _no_statistics(prob, p, f"the error bars of {', '.join(bad)} are not finite (the "
                              f"covariance overflows: singular values {S[-1]:.3g} to "
                              f"{S[0]:.3g}); {_ADVICE}")  # fmt: skip
    cond = float(S[0] / S[-1]) if S[-1] > 0 else math.inf
    if tiny.any():
        se = np.full(p, np.inf)
        warns.append("the Jacobian is rank deficient: a gauge or a parameter the data do not "
                     "determine is left free; fix it (see near_null)")  # fmt: skip
    v = Vt[-1]
    order = np.argsort(-np.abs(v))
    near = " ".join(f"{v[i]:+.3f}*{names[i]}" for i in order[:4] if abs(v[i]) > 0.05)
    near_null = f"smallest relative singular value {S[-1] / S[0]:.3e} along: {near}"
    collinear = []
    for i in range(p):
        for j in range(i + 1, p):
            if abs(corr[i, j]) > opts.correlation_warning:
                collinear.append(f"parameters {names[i]} and {names[j]} are near-collinear "
                                 f"(correlation {corr[i, j]:+.4f}); their error bars are "
                                 "large together")  # fmt: skip
    std = dict(zip(names, [float(s) for s in se], strict=True))
    for n in prob.model.param_names:
        if prob.specs[n].fixed:
            std[n] = None
    return dict(names=names, std_errors=std, correlation=corr, singular_values=S / S[0],
                condition_number=cond, near_null=near_null, collinear=collinear,
                warnings=warns)  # fmt: skip


__all__ = [
    "INPUT_SAMPLINGS", "FitError", "FitOptions", "FitResult", "Model", "ParamSpec", "Record",
    "fit", "predict", "simulate_record", "stage_inputs",
]  # fmt: skip
