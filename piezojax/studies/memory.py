"""Memory estimates of one closed-loop run of the studies, from its settings alone: the live
working set of one scenario of a forward chunk (the sweep sizes its chunks with it) and what a
reverse-mode gradient through ``sim.run.online_metrics`` keeps (tuning and the attack size
their batches with it). Both are upper bounds, independent of what is simulated."""

from __future__ import annotations

from typing import TYPE_CHECKING

from piezojax.sim.integrate import tableau
from piezojax.sim.run import block_length
from piezojax.sim.settings import SimSettings

if TYPE_CHECKING:
    from piezojax.studies.grid import SweepSpec


def bytes_per_scenario(settings: SimSettings, spec: SweepSpec, itemsize: int) -> int:
    """A conservative estimate of the live memory of one scenario in a chunk [bytes]: one block
    of hoisted stage inputs (4 signals × substeps × stages per step) plus the scan's carries
    and temporaries (×4 margin), independent of the horizon."""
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
