"""Memory estimates of one closed-loop run of the studies, from its settings alone: the live
working set of one scenario of a forward chunk (the sweep sizes its chunks with it) and what a
reverse-mode gradient through ``sim.run.online_metrics`` keeps (tuning and the attack size
their batches with it). Both are upper bounds, independent of what is simulated."""

from __future__ import annotations

from typing import TYPE_CHECKING

from piezojax.models.signals import GRID_ROW
from piezojax.sim.integrate import tableau
from piezojax.sim.run import block_length
from piezojax.sim.settings import SimSettings

if TYPE_CHECKING:
    from piezojax.studies.grid import SweepSpec


def bytes_per_scenario(settings: SimSettings, spec: SweepSpec, itemsize: int) -> int:
    """A conservative estimate of the live memory of one scenario in a chunk [bytes]: one block
    of hoisted stage inputs (4 signals × substeps × stages per step) plus the scan's carries
    and temporaries (×4 margin), and the disturbance's grid tables (``_grid_tables``),
    independent of the horizon."""
    B = block_length(settings.n_steps) if spec.block is None else spec.block
    stages = settings.substeps * tableau(settings.method).stages
    per_step = 4 * stages + 16
    return int((4 * (B * per_step + 64) + _grid_tables(spec, B, stages)) * itemsize)


def _grid_tables(spec: SweepSpec, B: int, stages: int) -> int:
    """The numbers of ``signals.sines_on_steps``'s tables for a family with sine or noise slots
    (0 without: its disturbance is evaluated directly): per slot, the in-row and stage phasors
    (re, im; made once per scenario, ``sim.loop.stage_tables``, and live through the run; the
    noise harmonics' are shared by a chunk, counted per scenario all the same) and a block's row
    phasors, and each group's (sines, noise) sums per step and stage offset."""
    n_slots = sum(spec.distribution.disturbance.slots()[1:])
    if n_slots == 0:
        return 0
    rows = min(B + 1, GRID_ROW)
    return 2 * (n_slots + 1) * (rows + stages * -(-(B + 1) // rows)) + 2 * (B + 1) * stages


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
