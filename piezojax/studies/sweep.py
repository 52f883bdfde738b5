r"""Monte Carlo sweeps: chunked ``vmap`` over scenarios, sharded over devices.

The engine has three layers, each a pure function of pytrees:

``online_metrics(params, scenario, settings, noise_std, noise_key)``
    One closed-loop run whose figures of merit are accumulated in the scan's carry instead of
    stored trajectories: memory is $O(1)$ in the horizon (only a block of ``block`` steps of
    hoisted signals lives at a time: an outer scan over blocks, an inner scan over steps). The
    metrics equal ``metrics.trajectory_metrics`` of ``simulate`` on the same run (tested):
    ``iae`` $\int|e|dt$ [mN·s], ``ise`` $\int e^2dt$ [mN²·s] (trapezoidal on the sample grid),
    ``max_abs_e`` [mN], ``max_abs_e_after_1s``, ``barrier_held`` ($|e| < l$ at every sample),
    ``first_violation_time`` [s] (inf if none), ``max_abs_u`` [V], ``u_min``, ``u_max``,
    ``max_abs_u_dot`` $\max|v|$ [V/s], ``ise_u_dot`` $\int v^2 dt$ [V²/s] (control effort),
    ``voltage_excess`` $\int \max(|u| - u_\mathrm{lim}, 0)^2 dt$ [V²·s] (0 without a limit),
    ``finite``, and ``soft_max_ratio``
    $\frac1\beta\log\sum_n e^{\beta |e_n|/l}$ (a smooth upper bound of $\max|e|/l$, within
    $\log(N+1)/\beta$; what the attack ascends).

``evaluate(seed, indices, spec, base)``
    Scenario ``indices`` of a sweep, ``vmap``-ed: scenario ``i`` is grid cell ``i // draws`` and
    random draw ``i % draws`` (common random numbers: draw ``r`` is the same in every cell, which
    makes maps smooth and cell-to-cell comparisons paired), drawn from
    ``fold_in(PRNGKey(seed), i % draws)``.

``run_sweep(spec, base, mesh=...)``
    All scenarios in chunks of ``chunk`` (from a memory budget), each chunk ``shard_map``-ed over
    a ``Mesh`` with one axis ``"batch"`` over every visible device; padded to a multiple of the
    device count. With ``jax.distributed.initialize()`` called first, ``jax.devices()`` spans all
    hosts and each process feeds its own shards (``make_array_from_callback``); results are
    gathered to every process. Since every scenario is computed from its own index and key,
    results do not depend on the chunk size or the number of devices (tested to 1e-12).
    Memory is one chunk's working set plus the per-scenario result columns: the indices are
    generated chunk by chunk, and a sweep whose columns cannot fit is refused before anything
    is compiled (``check_sweep_size``; ``limits``).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from piezojax import limits
from piezojax._pytree import replace
from piezojax.models.params import PHYSICAL_NAMES, PUBLISHED_FILE, TABLE_I
from piezojax.sim.loop import (
    LoopParams,
    Scenario,
    SimSettings,
)
from piezojax.sim.online import METRIC_NAMES, block_length, online_metrics
from piezojax.studies.scenarios import (
    Draw,
    ScenarioDistribution,
    draw,
    plant_from_vector,
    scenario_key,
)

#: Outcomes of the design conditions recorded per scenario (SPEC §1, §5).
CONDITION_NAMES = ("lemma5_holds", "observer_S_pd", "observer_hurwitz")


def design_conditions(params: LoopParams) -> dict[str, Array]:
    """``lemma5_holds`` ($B > |\\Gamma|$ of the true plant, SPEC §1), ``observer_S_pd``
    ($l_o < \\theta^3/k_o$, SPEC §2), ``observer_hurwitz`` ($\\theta > \\frac12\\sqrt[3]{k_o
    l_o}$, SPEC §5): outcomes to record, not errors."""
    P_, g = params.plant, params.observer
    return dict(
        lemma5_holds=P_.B > jnp.abs(P_.Gamma),
        observer_S_pd=g.l_o * g.k_o < g.theta**3,
        observer_hurwitz=g.theta > 0.5 * jnp.cbrt(g.k_o * g.l_o),
    )


# --------------------------------------------------------------------------------------------
# The sweep specification


#: Names a grid axis may set (``section.key``). ``plant.set``/``model.set``/``params.set`` take
#: a Table I set number (1-4; ``params.set`` sets plant and model together, as Figure 7 does).
#: ``sensor.delay`` takes an integer number of sample periods (``SimSettings.period``).
GRID_SECTIONS = ("plant", "model", "observer", "controller", "disturbance", "initial", "noise",
                 "params", "sensor")  # fmt: skip
_INITIAL_FIELDS = dict(f="f0", h="h0", f_hat="f_hat0", h_hat="h_hat0", delta_hat="delta_hat0")


def check_grid_name(name: str, params: LoopParams, scenario: Scenario, dist) -> None:
    """Raise ``ValueError`` unless ``name`` is a quantity a grid axis can set."""
    section, _, key = name.partition(".")
    if section not in GRID_SECTIONS or not key:
        raise ValueError(
            f"grid axis {name!r}: expected 'section.key' with section one of {GRID_SECTIONS}"
        )
    ok = {
        "plant": (*PHYSICAL_NAMES, "set"),
        "model": (*PHYSICAL_NAMES, "set"),
        "params": ("set",),
        "observer": ("theta", "l_o", "k_o"),
        "controller": tuple(
            f.name
            for f in dataclasses.fields(params.controller)
            if f.name not in ("kind", "feedback")
        ),
        "initial": tuple(_INITIAL_FIELDS),
        "noise": ("std",),
        "sensor": ("delay",),
    }
    if section == "disturbance":
        dist_fields = _disturbance_fields(scenario, dist)
        if key not in dist_fields:
            raise ValueError(
                f"grid axis {name!r}: the disturbance has no scalar field {key!r}; it has "
                f"{', '.join(dist_fields)}"
            )
        return
    if key not in ok[section]:
        raise ValueError(f"grid axis {name!r}: [{section}] has no {key!r}; know {ok[section]}")


def _disturbance_fields(scenario: Scenario, dist) -> tuple[str, ...]:
    if dist.disturbance.kind != "fixed":
        return ("gain",)
    d = scenario.disturbance
    if not dataclasses.is_dataclass(d):
        return ()
    return tuple(f.name for f in dataclasses.fields(d) if np.ndim(getattr(d, f.name)) == 0)


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A sweep: ``distribution`` of random scenarios, a grid of up to two axes (``axes``: pairs
    ``(name, values)``, every combination, first axis slowest), ``draws`` random draws per grid
    cell, ``seed``, ``chunk`` scenarios per vmapped chunk (``None``: from ``memory_mb``),
    ``beta`` of the smooth maximum and ``block`` steps per hoisted block."""

    distribution: ScenarioDistribution = ScenarioDistribution()
    axes: tuple[tuple[str, tuple[float, ...]], ...] = ()
    draws: int = 1
    seed: int = 0
    chunk: int | None = None
    memory_mb: float = 512.0
    beta: float = 50.0
    block: int | None = None

    def __post_init__(self):
        axes = tuple((str(n), tuple(float(v) for v in vals)) for n, vals in self.axes)
        object.__setattr__(self, "axes", axes)
        if len(axes) > 2:
            raise ValueError(f"a sweep grid has at most 2 axes, got {len(axes)}")
        if len({n for n, _ in axes}) != len(axes):
            raise ValueError("grid axes must have distinct names")
        for n, vals in axes:
            if not vals:
                raise ValueError(f"grid axis {n!r} has no values")
            if n == "sensor.delay" and any(v < 0 or v != round(v) for v in vals):
                raise ValueError(
                    f"grid axis 'sensor.delay' takes integers >= 0 (sample periods), got {vals}"
                )
        for name, low in (("draws", 1), ("seed", 0), ("chunk", 1), ("block", 1)):
            v = getattr(self, name)
            if v is None and name in ("chunk", "block"):
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")
        for name in ("memory_mb", "beta"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
            if v <= 0:
                raise ValueError(f"{name} must be > 0, got {v!r}")

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(v) for _, v in self.axes)

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.shape)) if self.axes else 1

    @property
    def n_scenarios(self) -> int:
        return self.n_cells * self.draws

    def cell_values(self) -> np.ndarray:
        """Grid values of every cell, shape ``(n_cells, n_axes)`` (first axis slowest)."""
        if not self.axes:
            return np.zeros((1, 0))
        mesh = np.meshgrid(*[np.asarray(v) for _, v in self.axes], indexing="ij")
        return np.stack([m.reshape(-1) for m in mesh], axis=-1)

    @property
    def max_delay(self) -> int:
        """The longest sensor delay [sample periods] any scenario of the sweep can have."""
        grid = [int(round(v)) for n, vals in self.axes if n == "sensor.delay" for v in vals]
        return max([self.distribution.delay_max, *grid])

    @property
    def noise_active(self) -> bool:
        return self.distribution.noise_std > 0 or any(n == "noise.std" for n, _ in self.axes)


def _apply_before(params: LoopParams, name: str, value, source: str = "table") -> LoopParams:
    """Grid values that set the nominal the random draw perturbs (plant, model, gains)."""
    section, _, key = name.partition(".")
    dtype = jnp.result_type(params.plant.A)
    value = jnp.asarray(value, dtype)
    if key == "set":
        table = {"table": TABLE_I, "file": PUBLISHED_FILE}[source]
        rows = jnp.asarray([[table[s][n] for n in PHYSICAL_NAMES] for s in (1, 2, 3, 4)], dtype)
        P_ = plant_from_vector(rows[jnp.clip(jnp.round(value).astype(jnp.int32) - 1, 0, 3)])
        if section in ("plant", "params"):
            params = replace(params, plant=P_)
        if section in ("model", "params"):
            params = replace(params, model=P_)
        return params
    if section in ("plant", "model", "observer", "controller"):
        sub = getattr(params, section)
        return replace(params, **{section: replace(sub, **{key: value})})
    return params


def _apply_after(d: Draw, name: str, value) -> Draw:
    """Grid values that override what was drawn (disturbance fields, initial state, noise)."""
    section, _, key = name.partition(".")
    dtype = jnp.result_type(d.params.plant.A)
    value = jnp.asarray(value, dtype)
    if section == "disturbance":
        dist = replace(d.scenario.disturbance, **{key: value})
        return replace(d, scenario=replace(d.scenario, disturbance=dist))
    if section == "initial":
        return replace(d, scenario=replace(d.scenario, **{_INITIAL_FIELDS[key]: value}))
    if section == "noise":
        return replace(d, noise_std=value)
    if section == "sensor":
        return replace(d, delay=jnp.round(value).astype(jnp.int32))
    return d


def scenario_draw(
    seed: int,
    index: Array,
    spec: SweepSpec,
    params: LoopParams,
    scenario: Scenario,
    settings: SimSettings,
    cell_values: Array,
) -> Draw:
    """Scenario ``index`` of the sweep (grid cell ``index // draws``, draw ``index % draws``)."""
    cell = index // spec.draws
    values = cell_values[cell]
    base = params
    for j, (name, _) in enumerate(spec.axes):
        base = _apply_before(base, name, values[j], spec.distribution.plant.source)
    d = draw(scenario_key(seed, index % spec.draws), spec.distribution, base, scenario,
             settings.t_end)  # fmt: skip
    # then the values that override what was drawn (disturbance, initial state, noise)
    for j, (name, _) in enumerate(spec.axes):
        d = _apply_after(d, name, values[j])
    return d


def evaluate_one(seed, index, spec, params, scenario, settings, cell_values) -> dict[str, Array]:
    """Metrics, design conditions and the drawn values of one scenario (traceable)."""
    d = scenario_draw(seed, index, spec, params, scenario, settings, cell_values)
    key = d.noise_key if spec.noise_active else None
    m = online_metrics(d.params, d.scenario, settings, d.noise_std, key, beta=spec.beta,
                       block=spec.block, delay=d.delay)  # fmt: skip
    out = dict(m, **design_conditions(d.params))
    for n in PHYSICAL_NAMES:
        out[f"plant.{n}"] = getattr(d.params.plant, n)
    if hasattr(d.scenario.disturbance, "gain"):
        out["disturbance.gain"] = d.scenario.disturbance.gain
    out["initial.f"] = d.scenario.f0
    out["noise.std"] = d.noise_std
    out["sensor.delay"] = d.delay
    return out


# --------------------------------------------------------------------------------------------
# Chunks, devices, the whole sweep


def batch_mesh(devices: Sequence | None = None) -> Mesh:
    """A 1-D ``Mesh`` named ``"batch"`` over ``devices`` (default: every device of every
    process, i.e. of every host after ``jax.distributed.initialize()``)."""
    devs = np.asarray(jax.devices() if devices is None else list(devices))
    return Mesh(devs, ("batch",))


def bytes_per_scenario(settings: SimSettings, spec: SweepSpec, itemsize: int) -> int:
    """A conservative estimate of the live memory of one scenario in a chunk [bytes]: one block
    of hoisted stage inputs (4 signals × substeps × stages per step) plus the scan's carries
    and temporaries (×4 margin), independent of the horizon."""
    from piezojax.sim.integrate import tableau

    B = block_length(settings.n_steps) if spec.block is None else spec.block
    per_step = 4 * settings.substeps * tableau(settings.method).stages + 16
    return int(4 * (B * per_step + 64) * itemsize)


def gradient_bytes(settings: SimSettings, itemsize: int, checkpoint: bool = False,
                   block: int | None = None) -> int:  # fmt: skip
    """An upper bound of the memory [bytes] that one run's reverse-mode gradient through
    ``online_metrics`` keeps: 160 numbers per integration step (the step inputs, hoisted stage
    inputs and carries the reverse pass stores), for every step, or with ``checkpoint`` for
    one block of steps plus a 64-number carry per block."""
    N = settings.n_steps
    per_step = 160 * settings.substeps * itemsize
    if not checkpoint:
        return (N + 1) * per_step
    B = block_length(N) if block is None else block
    return B * per_step + (N // B + 1) * 64 * itemsize


def chunk_size(settings: SimSettings, spec: SweepSpec, itemsize: int, n_devices: int) -> int:
    """Scenarios per chunk: ``spec.chunk`` or what ``spec.memory_mb`` allows, capped at the
    sweep's size and rounded up to a multiple of the device count."""
    if spec.chunk is not None:
        c = spec.chunk
    else:
        c = int(spec.memory_mb * 2**20 // bytes_per_scenario(settings, spec, itemsize))
        c = max(1, min(c, 8192))
    c = min(c, spec.n_scenarios)
    return int(math.ceil(c / n_devices) * n_devices)


def result_bytes_per_scenario(spec: SweepSpec) -> int:
    """An upper bound of the memory [bytes] one scenario's results take from the chunk's output
    to ``sweep.csv``: every column (index, cell, draw, grid values, drawn values, metrics,
    conditions) as 8 bytes, three times (``SweepResult.columns``, the CLI's float copies, and
    the table ``io.write_csv`` stacks from them)."""
    n_columns = (3 + len(spec.axes) + len(METRIC_NAMES) + len(CONDITION_NAMES)
                 + len(PHYSICAL_NAMES) + 5)  # fmt: skip
    return 3 * 8 * n_columns


def check_sweep_size(spec: SweepSpec, n_total: int, chunk_bytes: int = 0) -> None:
    """Raise ``limits.TooLarge`` (a ``ValueError``) naming ``sweep.draws`` if the per-scenario
    results of ``n_total`` scenarios (and a chunk's working set, ``chunk_bytes``) would not fit
    in memory, or if the sweep's scenario indices would overflow int32. Nothing else of a sweep
    grows with its size: the indices are generated chunk by chunk."""
    per = result_bytes_per_scenario(spec)
    grid = f" x {spec.n_cells} grid cells" if spec.axes else ""
    what = (f"'sweep.draws' = {spec.draws}{grid} ({n_total:.3g} scenarios, their per-scenario "
            "results)")  # fmt: skip
    avail = limits.available_memory()
    fit = "" if avail is None else (
        f" (about {max(int((limits.MEMORY_FRACTION * avail - chunk_bytes) // per), 0):.3g} "
        "scenarios fit)"
    )  # fmt: skip
    remedy = (f"use fewer draws{fit}, or sweep the first N scenarios only (piezojax sweep "
              "--limit N, run_sweep(limit=N)) and the rest as separate sweeps")  # fmt: skip
    if chunk_bytes > n_total * per:  # the chunk, not the results, takes the memory
        what = f"'sweep.memory_mb' = {spec.memory_mb:g} (or sweep.chunk: one chunk's working set)"
        remedy = "use a smaller sweep.memory_mb or sweep.chunk"
    limits.check_memory(n_total * per + chunk_bytes, what, remedy)
    limits.check_int32(spec.n_scenarios, f"'sweep.draws' = {spec.draws}{grid} "
                       f"({spec.n_scenarios:.3g} scenarios)", "use fewer draws")  # fmt: skip


@dataclasses.dataclass
class SweepResult:
    """Per-scenario columns (``index``, ``cell``, ``draw``, grid values, drawn values, metrics,
    conditions; NumPy arrays of length ``n_scenarios``) and run statistics."""

    spec: SweepSpec
    columns: dict[str, np.ndarray]
    wall_time_s: float
    compile_time_s: float
    n_devices: int
    chunk: int
    t_end: float

    @property
    def throughput(self) -> float:
        """Scenario-seconds simulated per wall-clock second (compilation excluded)."""
        n = int(np.asarray(self.columns["index"]).size)
        return n * self.t_end / max(self.wall_time_s, 1e-12)


def make_chunk_fn(spec: SweepSpec, settings: SimSettings, mesh: Mesh | None) -> Callable:
    """``fn(indices, params, scenario, cell_values) -> dict of per-scenario arrays``, jitted;
    with ``mesh``, the batch axis of ``indices`` and of the outputs is sharded over it."""

    def local(indices, params, scenario, cell_values):
        f = lambda i: evaluate_one(spec.seed, i, spec, params, scenario, settings,  # noqa: E731
                                   cell_values)  # fmt: skip
        return jax.vmap(f)(indices)

    if mesh is None:
        return jax.jit(local)
    return jax.jit(
        jax.shard_map(local, mesh=mesh, in_specs=(P("batch"), P(), P(), P()),
                      out_specs=P("batch"), check_vma=False)
    )  # fmt: skip


def with_max_delay(settings: SimSettings, spec: SweepSpec) -> SimSettings:
    """``settings`` with ``max_delay`` at least the sweep's longest sensor delay."""
    if spec.max_delay > settings.max_delay:
        return settings.replace(max_delay=spec.max_delay)
    return settings


def _put_indices(idx: np.ndarray, mesh: Mesh | None):
    if mesh is None:
        return jnp.asarray(idx)
    sharding = NamedSharding(mesh, P("batch"))
    return jax.make_array_from_callback(idx.shape, sharding, lambda sl: idx[sl])


def _fetch(tree):
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        tree = multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree.map(np.asarray, tree)


_COMPILED: dict = {}  # compiled chunk functions of this process, by everything they depend on


def run_sweep(
    spec: SweepSpec,
    params: LoopParams,
    scenario: Scenario,
    settings: SimSettings,
    *,
    mesh: Mesh | None | str = "auto",
    progress: bool = False,
    limit: int | None = None,
    long_run_s: float | None = None,
) -> SweepResult:
    """Evaluate every scenario of ``spec`` (or the first ``limit``) in chunks.

    ``mesh="auto"``: shard over all devices when there are several, else plain ``jit``;
    ``None``: one device; or a ``Mesh`` with axis ``"batch"``. ``progress``: a tqdm bar over
    chunks. The first chunk is compiled ahead of time and its compile time reported apart.
    ``settings.max_delay`` is raised to ``spec.max_delay`` when the sweep asks for longer sensor
    delays (the buffer only; results do not depend on it beyond that).

    Memory: one chunk's working set plus the per-scenario result columns, preallocated once;
    a sweep whose columns cannot fit is refused before anything is compiled
    (``check_sweep_size``). A sweep projected, at the first chunk's rate, to take longer than
    ``long_run_s`` (default ``limits.LONG_RUN_S``) says how long in a ``UserWarning``.
    """
    settings = with_max_delay(settings, spec)
    if mesh == "auto":
        mesh = batch_mesh() if len(jax.devices()) > 1 else None
    n_dev = 1 if mesh is None else mesh.devices.size
    itemsize = jnp.dtype(jnp.result_type(params.plant.A)).itemsize
    n_total = spec.n_scenarios if limit is None else min(limit, spec.n_scenarios)
    C = chunk_size(settings, spec, itemsize, n_dev)
    C = min(C, int(math.ceil(max(n_total, 1) / n_dev) * n_dev))
    check_sweep_size(spec, n_total, C * bytes_per_scenario(settings, spec, itemsize))
    cells = np.asarray(spec.cell_values(), jnp.result_type(params.plant.A))
    # host (NumPy) leaves: replicated inputs of the sharded function on every process
    params, scenario = jax.tree.map(np.asarray, (params, scenario))
    t0 = time.perf_counter()
    first = _put_indices(np.arange(C, dtype=np.int32) % max(n_total, 1), mesh)
    sig = jax.tree.map(lambda a: (jnp.shape(a), jnp.result_type(a)), (params, scenario, cells))
    cache_key = (spec, settings, mesh, C, jax.tree.structure(sig), tuple(jax.tree.leaves(sig)))
    compiled = _COMPILED.get(cache_key)
    if compiled is None:
        fn = make_chunk_fn(spec, settings, mesh)
        compiled = fn.lower(first, params, scenario, cells).compile()
        if len(_COMPILED) > 16:
            _COMPILED.clear()
        _COMPILED[cache_key] = compiled
    compile_time = time.perf_counter() - t0
    cols = None  # the result columns, allocated at the first chunk's dtypes
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_total, unit="scenario", desc="sweep", leave=False)
    eta = limits.Eta(f"this sweep of {n_total} scenarios",
                     "interrupt it (Ctrl-C) and use fewer draws, or --limit N for a part of it",
                     long_run_s, "scenarios")  # fmt: skip
    t1 = time.perf_counter()
    for s0 in range(0, n_total, C):  # a range, not a list: nothing grows with the sweep's size
        n_real = min(C, n_total - s0)
        idx = np.arange(s0, s0 + C, dtype=np.int64)
        idx[n_real:] = idx[0]  # pad the last chunk with a repeat, dropped below
        out = _fetch(compiled(_put_indices(idx.astype(np.int32), mesh), params, scenario, cells))
        if cols is None:
            cols = {k: np.empty((n_total, *v.shape[1:]), v.dtype) for k, v in out.items()}
        for k, v in out.items():
            cols[k][s0 : s0 + n_real] = v[:n_real]
        if bar is not None:
            bar.update(n_real)
        eta.update(s0 + n_real, n_total, time.perf_counter() - t1)
    wall = time.perf_counter() - t1
    if bar is not None:
        bar.close()
    index = np.arange(n_total)
    columns = dict(index=index, cell=index // spec.draws, draw=index % spec.draws)
    values = spec.cell_values()
    for j, (name, _) in enumerate(spec.axes):
        columns[f"grid.{name}"] = values[index // spec.draws, j]
    drawn = [k for k in cols if k not in METRIC_NAMES and k not in CONDITION_NAMES]
    for k in (*sorted(drawn), *METRIC_NAMES, *CONDITION_NAMES):
        columns[k] = cols[k]
    return SweepResult(spec, columns, wall, compile_time, n_dev, C, settings.t_end)


# --------------------------------------------------------------------------------------------
# Summaries


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion k/n."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


QUANTILES = (0.5, 0.9, 0.99, 1.0)


def summarize_group(cols: dict[str, np.ndarray], mask: np.ndarray, max_failures: int = 50,
                    seed: int = 0) -> dict:  # fmt: skip
    """Summary of the scenarios selected by ``mask``: probability that $|e| < l$ held (with a
    Wilson interval), quantiles of max|e| and iae, rates of non-finite runs and of violated
    design conditions, and the first failing scenarios (index, draw: the draw's key is
    ``fold_in(PRNGKey(seed), draw)``)."""
    n = int(mask.sum())
    held = cols["barrier_held"][mask] & cols["finite"][mask]
    k = int(held.sum())

    def q(name):
        x = cols[name][mask].astype(float)
        x = x[np.isfinite(x)]
        if x.size == 0:
            return {f"q{int(round(p * 100))}": None for p in QUANTILES}
        return {("max" if p == 1.0 else f"q{int(round(p * 100))}"): float(np.quantile(x, p))
                for p in QUANTILES}  # fmt: skip

    fail = np.flatnonzero(mask)[~held]
    return dict(
        n=n,
        p_barrier_held=k / n if n else None,
        p_barrier_held_95ci=wilson_interval(k, n),
        n_failed=n - k,
        n_nonfinite=int((~cols["finite"][mask]).sum()),
        max_abs_e=q("max_abs_e"),
        max_abs_e_after_1s=q("max_abs_e_after_1s"),
        iae=q("iae"),
        max_abs_u=q("max_abs_u"),
        p_lemma5_violated=float((~cols["lemma5_holds"][mask]).mean()) if n else None,
        p_observer_S_not_pd=float((~cols["observer_S_pd"][mask]).mean()) if n else None,
        p_observer_not_hurwitz=float((~cols["observer_hurwitz"][mask]).mean()) if n else None,
        failing=[
            dict(index=int(i), draw=int(cols["draw"][i]), seed=seed) for i in fail[:max_failures]
        ],  # fmt: skip
    )


def summarize(result: SweepResult) -> dict:
    """``summary.json``'s content: overall and per-grid-cell summaries, and the run's size,
    devices, chunk, wall and compile times and throughput (scenario-seconds per second)."""
    cols, spec = result.columns, result.spec
    n = cols["index"].size
    cells = []
    values = spec.cell_values()
    for c in range(spec.n_cells):
        mask = cols["cell"] == c
        if not mask.any():
            continue
        grid = {name: float(values[c, j]) for j, (name, _) in enumerate(spec.axes)}
        cells.append(dict(cell=c, grid=grid, **summarize_group(cols, mask, 10, spec.seed)))
    return dict(
        overall=summarize_group(cols, np.ones(n, bool), 50, spec.seed),
        cells=cells,
        run=dict(
            n_scenarios=int(n),
            draws_per_cell=spec.draws,
            n_cells=spec.n_cells,
            grid={name: list(v) for name, v in spec.axes},
            seed=spec.seed,
            t_end=result.t_end,
            n_devices=result.n_devices,
            chunk=result.chunk,
            wall_time_s=result.wall_time_s,
            compile_time_s=result.compile_time_s,
            scenario_seconds_per_second=result.throughput,
        ),  # fmt: skip
    )


def probability_map(result: SweepResult) -> np.ndarray:
    """P(barrier held) per grid cell, shaped as the grid (``spec.shape``)."""
    cols, spec = result.columns, result.spec
    held = (cols["barrier_held"] & cols["finite"]).astype(float)
    p = np.full(spec.n_cells, np.nan)
    for c in range(spec.n_cells):
        m = cols["cell"] == c
        if m.any():
            p[c] = held[m].mean()
    return p.reshape(spec.shape or (1,))


# --------------------------------------------------------------------------------------------
# Configuration files


def _axis_from_table(i: int, t: dict) -> tuple[str, tuple[float, ...]]:
    from piezojax.config.common import ConfigError

    where = f"sweep.axis[{i}]"
    allowed = ("name", "values", "start", "stop", "num", "log")
    for k in t:
        if k not in allowed:
            raise ConfigError(f"unknown key '{where}.{k}'; allowed: {', '.join(allowed)}")
    if "name" not in t:
        raise ConfigError(f"missing key '{where}.name' (e.g. \"disturbance.gain\")")
    if "values" in t:
        if any(k in t for k in ("start", "stop", "num", "log")):
            raise ConfigError(f"'{where}': give either values or start/stop/num, not both")
        vals = t["values"]
        if not isinstance(vals, list) or not vals:
            raise ConfigError(f"'{where}.values' must be a non-empty list of numbers")
    else:
        for k in ("start", "stop", "num"):
            if k not in t:
                raise ConfigError(f"missing key '{where}.{k}' (or give '{where}.values')")
        if not isinstance(t["num"], int) or t["num"] < 1:
            raise ConfigError(f"'{where}.num' must be an integer >= 1, got {t['num']!r}")
        if t.get("log", False):
            if t["start"] <= 0 or t["stop"] <= 0:
                raise ConfigError(f"'{where}': log spacing needs start, stop > 0")
            vals = np.geomspace(t["start"], t["stop"], t["num"]).tolist()
        else:
            vals = np.linspace(t["start"], t["stop"], t["num"]).tolist()
    for v in vals:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"'{where}' values must be finite numbers, got {v!r}")
    return str(t["name"]), tuple(float(v) for v in vals)


_SWEEP_KEYS = ("seed", "draws", "chunk", "memory_mb", "beta", "block", "axis", "scenarios")


def parse_sweep_config(raw: dict):
    """Split a sweep configuration into the base ``Config`` (every section but ``[sweep]``,
    parsed by ``config.parse_config``) and a ``SweepSpec`` from ``[sweep]``::

        [sweep]
        seed = 0
        draws = 1000             # random draws per grid cell
        memory_mb = 512          # chunk size from a memory budget (or chunk = 1024)
        [[sweep.axis]]           # up to two axes; every combination is swept
        name = "disturbance.gain"
        values = [1.0, 3.0]      # or start, stop, num (and log = true)
        [sweep.scenarios]        # scenarios.distribution_from_table
        ...
    """
    from piezojax.config.common import ConfigError, integer, number
    from piezojax.config.simulation import split_config
    from piezojax.studies.scenarios import distribution_from_table

    config, sw = split_config(raw, "sweep", _SWEEP_KEYS, "a sweep config")
    dist = distribution_from_table(sw.get("scenarios", {}), "sweep.scenarios")
    axes_t = sw.get("axis", [])
    if isinstance(axes_t, dict):
        axes_t = [axes_t]
    axes = tuple(_axis_from_table(i, t) for i, t in enumerate(axes_t))
    for name, _ in axes:
        try:
            check_grid_name(name, config.params, config.scenario, dist)
        except ValueError as err:
            raise ConfigError(str(err)) from None
    ints = {}
    for k, default, low in (("seed", 0, 0), ("draws", 1, 1), ("chunk", None, 1),
                            ("block", None, 1)):  # fmt: skip
        v = sw.get(k, default)
        ints[k] = v if v is None else integer("sweep", k, v, low)
    # memory_mb sizes the chunks (a budget in MiB) and beta is the smooth maximum's sharpness:
    # both finite and > 0 (a NaN budget cannot size anything)
    reals = {k: number("sweep", k, sw.get(k, default), positive=True)
             for k, default in (("memory_mb", 512.0), ("beta", 50.0))}  # fmt: skip
    if ints["block"] is not None and config.settings.n_steps % ints["block"]:
        raise ConfigError(
            f"'sweep.block' = {ints['block']} must divide the number of steps "
            f"{config.settings.n_steps}"
        )
    try:
        spec = SweepSpec(
            distribution=dist, axes=axes, draws=ints["draws"], seed=ints["seed"],
            chunk=ints["chunk"], memory_mb=reals["memory_mb"], beta=reals["beta"],
            block=ints["block"],
        )  # fmt: skip
    except ValueError as err:
        raise ConfigError(f"[sweep]: {err}") from None
    return config, spec


def reproduce(spec: SweepSpec, params: LoopParams, scenario: Scenario, settings: SimSettings,
              index: int) -> tuple[Draw, Array | None]:  # fmt: skip
    """Scenario ``index`` of a sweep as a ``Draw`` and its measurement noise (the ``noise``
    argument of ``simulate``, ``None`` if the sweep has none): re-simulate any row of
    ``sweep.csv`` with ``simulate(d.params, d.scenario, with_max_delay(settings, spec), noise,
    delay=int(d.delay))``."""
    from piezojax.studies.scenarios import noise_sequence

    settings = with_max_delay(settings, spec)
    cells = jnp.asarray(spec.cell_values(), jnp.result_type(params.plant.A))
    d = scenario_draw(spec.seed, jnp.asarray(index, jnp.int32), spec, params, scenario,
                      settings, cells)  # fmt: skip
    noise = noise_sequence(d, settings.n_steps + 1) if spec.noise_active else None
    return d, noise
