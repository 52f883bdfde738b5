r"""Monte Carlo sweeps: chunked ``vmap`` over scenarios, sharded over devices.

The engine has three layers, each a pure function of pytrees, each in its own module:

``sim.run.online_metrics(params, scenario, settings, noise_std, noise_key)``
    One closed-loop run whose figures of merit are accumulated in the scan's carry instead of
    stored trajectories: memory is $O(1)$ in the horizon. Its metrics (``METRIC_NAMES``) equal
    ``metrics.trajectory_metrics`` of ``simulate`` on the same run (tested).

``studies.grid.evaluate_one(seed, index, spec, ...)``
    Scenario ``index`` of a sweep: grid cell ``index // draws`` and random draw
    ``index % draws`` (common random numbers: draw ``r`` is the same in every cell, which makes
    maps smooth and cell-to-cell comparisons paired), drawn from
    ``fold_in(PRNGKey(seed), index % draws)``.

``run_sweep(spec, base, mesh=...)`` (here)
    All scenarios in chunks of ``chunk`` (from a memory budget), each chunk ``shard_map``-ed over
    a ``Mesh`` with one axis ``"batch"`` over every visible device; padded to a multiple of the
    device count (``studies.chunks``). With ``jax.distributed.initialize()`` called first,
    ``jax.devices()`` spans all hosts and each process feeds its own shards
    (``make_array_from_callback``); results are gathered to every process. Since every
    scenario is computed from its own index and key, results do not depend on the chunk size
    or the number of devices (tested to 1e-12). Memory is one chunk's working set plus the
    per-scenario result columns: the indices are generated chunk by chunk, and a sweep whose
    columns cannot fit is refused before anything is compiled (``check_sweep_size``;
    ``limits``).

The results and their summaries are in ``studies.summaries``; the ``[sweep]`` configuration
is parsed by ``config.sweep.parse_sweep_config``. This module re-exports the names of the
sweep's modules that the API and the tests use.
"""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from piezojax import limits
from piezojax._xla import cache as compile_cache
from piezojax.sim.loop import LoopParams, Scenario
from piezojax.sim.metrics import METRIC_NAMES
from piezojax.sim.run import online_metrics
from piezojax.sim.settings import SimSettings
from piezojax.studies.chunks import (
    batch_mesh,
    check_sweep_size,
    chunk_size,
    gather,
    make_chunk_fn,
    put_indices,
    result_bytes_per_scenario,
)
from piezojax.studies.fit_plants import plant_dtype
from piezojax.studies.grid import (
    CONDITION_NAMES,
    GRID_SECTIONS,
    SweepSpec,
    check_grid_name,
    design_conditions,
    evaluate_one,
    reproduce,
    scenario_draw,
    with_max_delay,
)
from piezojax.studies.memory import bytes_per_scenario, gradient_bytes
from piezojax.studies.summaries import (
    QUANTILES,
    SweepResult,
    probability_map,
    summarize,
    summarize_group,
    wilson_interval,
)

__all__ = [
    "CONDITION_NAMES", "GRID_SECTIONS", "METRIC_NAMES", "QUANTILES", "SweepResult", "SweepSpec",
    "batch_mesh", "bytes_per_scenario", "check_grid_name", "check_sweep_size", "chunk_size",
    "design_conditions", "evaluate_one", "gradient_bytes", "make_chunk_fn", "online_metrics",
    "probability_map", "replay", "reproduce", "result_bytes_per_scenario", "run_sweep",
    "scenario_draw",
    "summarize", "summarize_group", "wilson_interval", "with_max_delay",
]  # fmt: skip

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
    itemsize = jnp.dtype(plant_dtype(params.plant)).itemsize
    n_total = spec.n_scenarios if limit is None else min(limit, spec.n_scenarios)
    C = chunk_size(settings, spec, itemsize, n_dev)
    C = min(C, int(math.ceil(max(n_total, 1) / n_dev) * n_dev))
    check_sweep_size(spec, n_total, C * bytes_per_scenario(settings, spec, itemsize))
    cells = np.asarray(spec.cell_values(), plant_dtype(params.plant))
    # host (NumPy) leaves: replicated inputs of the sharded function on every process
    params, scenario = jax.tree.map(np.asarray, (params, scenario))
    t0 = time.perf_counter()
    first = put_indices(np.arange(C, dtype=np.int32) % max(n_total, 1), mesh)
    sig = jax.tree.map(lambda a: (jnp.shape(a), jnp.result_type(a)), (params, scenario, cells))
    cache_key = (spec, settings, mesh, C, jax.tree.structure(sig), tuple(jax.tree.leaves(sig)))
    compiled = _COMPILED.get(cache_key)
    if compiled is None:
        fn = make_chunk_fn(spec, settings, mesh)
        # kept whole in the persistent cache where the CLI turned it on (piezojax._xla.cache):
        # a rerun with other values loads it without tracing the vmapped loop again
        compiled = compile_cache.compiled(fn, (first, params, scenario, cells), name="sweep",
                                          static=(spec, settings, C, mesh is None))  # fmt: skip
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
        out = gather(compiled(put_indices(idx.astype(np.int32), mesh), params, scenario, cells))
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


def replay(spec: SweepSpec, params: LoopParams, scenario: Scenario, settings: SimSettings,
           indices, save: tuple[str, ...] = ("t", "e", "delta")) -> dict[str, np.ndarray]:  # fmt: skip
    """The signals ``save`` of the sweep's scenarios ``indices`` (each as ``reproduce`` and
    ``simulate`` give it, shape ``(len(indices), n_samples)``), in one vmapped program kept in
    the persistent compilation cache where it is on (``piezojax._xla.cache.compiled``)."""
    from piezojax.sim.run import simulate

    s = with_max_delay(settings, spec).replace(save=tuple(save))
    idx = np.asarray(indices, np.int32)
    params, scenario = jax.tree.map(np.asarray, (params, scenario))

    def one(i, params, scenario):
        d, noise = reproduce(spec, params, scenario, s, i)
        return simulate(d.params, d.scenario, s, noise, check=False, delay=d.delay).signals

    fn = jax.jit(jax.vmap(one, in_axes=(0, None, None)))
    run = compile_cache.compiled(fn, (idx, params, scenario), name="sweep_replay",
                                 static=(spec, s))  # fmt: skip
    return jax.tree.map(np.asarray, run(idx, params, scenario))
