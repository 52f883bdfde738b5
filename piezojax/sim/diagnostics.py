"""What ``simulate`` checks around a run: that its trajectory fits in memory before it is
allocated (``check_simulation_size``), and that it stayed finite (``check_finite``, which raises
``SimulationDiverged`` saying when and what)."""

from __future__ import annotations

import numpy as np

from piezojax import limits
from piezojax.sim.integrate import tableau
from piezojax.sim.settings import SimSettings


class SimulationDiverged(RuntimeError):
    """The closed loop's state became non-finite; the message says when and what."""


def simulation_bytes(settings: SimSettings, itemsize: int = 8, batch: int = 1) -> int:
    """An upper bound of the memory [bytes] that ``simulate`` allocates for ``batch`` runs:
    per sample, the saved signals three times (the scan's output, its concatenation with the
    last sample, and the table a caller stacks to write them, as ``io.write_csv`` does), the
    hoisted stage inputs (4 signals x substeps x stages) and the noise, in ``itemsize`` bytes
    each, plus the int32 step index. The CPU backend's own buffers are not counted."""
    n_saved = len(settings.signals)
    hoisted = 4 * settings.substeps * tableau(settings.method).stages if settings.hoist else 0
    per_sample = itemsize * (3 * n_saved + hoisted + 1) + 4
    return int(batch) * (settings.n_steps + 1) * per_sample


def check_simulation_size(settings: SimSettings, itemsize: int = 8, batch: int = 1) -> None:
    """Raise ``limits.TooLarge`` (a ``ValueError``), naming ``simulation.t_end``, if the
    trajectory of ``simulate`` would not fit in memory (``simulation_bytes`` against
    ``limits.available_memory``) or its steps would overflow the int32 step counter."""
    N = settings.n_steps
    what = (f"'simulation.t_end' = {settings.t_end:g} s ({N:.3g} steps of {settings.period:g} s, "
            f"{len(settings.signals)} saved signals"
            + (f", batch {batch}" if batch != 1 else "") + ")")  # fmt: skip
    remedy = ("use a shorter t_end or a larger dt, or compute the metrics only, whose memory "
              "does not grow with t_end: a one-draw sweep ([sweep] draws = 1, piezojax sweep)")  # fmt: skip
    limits.check_memory(simulation_bytes(settings, itemsize, batch), what, remedy)
    limits.check_int32(N + 1, what, "use a shorter t_end or a larger dt")


def check_finite(traj, params, settings: SimSettings) -> None:
    """Raise ``SimulationDiverged`` if ``traj`` (a ``Trajectory`` of ``params``, a
    ``LoopParams``) records a non-finite step (unbatched only)."""
    bad = np.asarray(traj.nonfinite_step)
    if bad.ndim or int(bad) < 0:
        if bad.ndim and np.any(bad >= 0):
            idx = np.flatnonzero(bad.reshape(-1) >= 0)
            raise SimulationDiverged(
                f"{idx.size} of {bad.size} simulations became non-finite (first: batch index "
                f"{idx[0]} at step {int(bad.reshape(-1)[idx[0]])})"
            )
        return
    n = int(bad)
    t = n * settings.period
    sig = {k: np.asarray(v)[n] for k, v in traj.signals.items()}
    last = ", ".join(f"{k} = {sig[k]:.4g}" for k in ("f", "e", "u", "u_dot", "h") if k in sig)
    why = []
    if "e" in traj.signals:
        e = np.abs(np.asarray(traj.signals["e"])[: n + 1])
        l = float(params.controller.l)
        over = np.flatnonzero(e >= l)
        if params.controller.kind.startswith("blf") and over.size:
            why.append(
                f"|e| first reached the barrier l = {l} at t = {over[0] * settings.period:.4g} s, "
                "where (l^2 - e^2) changes sign and the law pushes the wrong way"
            )
    why.append(f"try a smaller dt (now {settings.dt}) or check the gains")
    raise SimulationDiverged(
        f"the closed loop became non-finite in the step from t = {t:.6g} s (step {n}); "
        f"last finite values: {last}; " + "; ".join(why)
    )


__all__ = ["SimulationDiverged", "check_finite", "check_simulation_size", "simulation_bytes"]
