"""How a sweep is cut and spread: chunks of scenarios sized from a memory budget, each
``vmap``-ed and ``shard_map``-ed over a ``Mesh`` with one axis ``"batch"`` over every visible
device (padded to a multiple of the device count), and the checks that refuse a sweep whose
results cannot fit before anything is compiled.

With ``jax.distributed.initialize()`` called first, ``jax.devices()`` spans all hosts and each
process feeds its own shards (``put_indices``: ``make_array_from_callback``); the results are
gathered to every process (``gather``). Every scenario is computed from its own index and key,
so results do not depend on the chunk size or the number of devices.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from piezojax import limits
from piezojax.models.params import PHYSICAL_NAMES
from piezojax.sim.metrics import METRIC_NAMES
from piezojax.sim.settings import SimSettings
from piezojax.studies.grid import CONDITION_NAMES, SweepSpec, evaluate_one
from piezojax.studies.memory import bytes_per_scenario


def batch_mesh(devices: Sequence | None = None) -> Mesh:
    """A 1-D ``Mesh`` named ``"batch"`` over ``devices`` (default: every device of every
    process, i.e. of every host after ``jax.distributed.initialize()``)."""
    devs = np.asarray(jax.devices() if devices is None else list(devices))
    return Mesh(devs, ("batch",))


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


def put_indices(idx: np.ndarray, mesh: Mesh | None):
    """The scenario indices ``idx`` of a chunk as a device array, sharded over ``mesh``
    (each process supplies its own shards), or on the default device without one."""
    if mesh is None:
        return jnp.asarray(idx)
    sharding = NamedSharding(mesh, P("batch"))
    return jax.make_array_from_callback(idx.shape, sharding, lambda sl: idx[sl])


def gather(tree):
    """A chunk's outputs as NumPy arrays on this process, gathered from every process
    when there are several."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        tree = multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree.map(np.asarray, tree)
