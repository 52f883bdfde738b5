"""A sweep's results (``SweepResult``: one column per quantity, one row per scenario) and their
summaries: the probability that $|e| < l$ held with a Wilson interval, quantiles of the figures
of merit, the rates of violated design conditions, the first failing scenarios (overall and per
grid cell: ``summary.json``) and the probability map over the grid."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from piezojax.studies.grid import SweepSpec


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
