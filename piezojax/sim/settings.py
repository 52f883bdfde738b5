r"""The static settings of a simulation (``SimSettings``): horizon, step, loop mode, integrator.

Physics only: how a gradient is computed is not a setting but an argument of ``simulate``
(``piezojax.gradients``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from piezojax.sim.integrate import tableau

#: Every signal ``simulate`` can return, in the order of the CSV columns.
SIGNAL_NAMES = (
    "t", "f", "f_ref", "f_ref_rate", "e", "u", "u_dot", "h", "h_dot", "f_hat", "h_hat",
    "h_hat_dot", "delta", "delta_hat", "int_e", "sigma1_arg", "sigma1", "sigma2_arg", "sigma2",
)  # fmt: skip

MODES = ("paper", "sampled")
WIRINGS = ("published", "voltage")
MEASUREMENTS = ("continuous", "held")


@dataclasses.dataclass(frozen=True)
class SimSettings:
    r"""Static settings of a simulation (hashable: part of the ``jit`` cache key).

    ``t_end`` [s], ``dt`` [s] integration step, ``mode`` "paper" | "sampled" (SPEC §5),
    ``method`` "dopri5" | "rk4" | "euler", ``Ts`` [s] controller period of the sampled mode (a
    multiple of ``dt``; default ``dt``), ``clip`` the published ±100 rate limit (paper mode),
    ``hoist`` evaluates the signals on the whole grid before the scan (faster; ``False``
    evaluates them inside the step, which keeps memory flat for large batches of distinct
    signals), ``save`` names the returned signals (``None`` = all of ``SIGNAL_NAMES``),
    ``wiring`` (paper mode only) "published" feeds the controller's "u" input from the delayed,
    clipped plant h' as the published model does (SPEC §3), "voltage" from the voltage u as the
    equations say (the sampled mode always does). ``max_delay`` (integer >= 0) the longest
    sensor delay, in sample periods ``period``, that a step can be asked for (input
    ``"delay"``): the length of the carry's buffer of past measured forces (0: no buffer).
    ``measurement`` (sampled mode only) "continuous" lets the observer and ∫e see the measured
    force at every solver stage; "held" is what firmware sees (SPEC §5): the controller reads
    $y_k$, $f^d(t_k)$, $f^{d\prime}(t_k)$ once per period and integrates its own states with
    them held (``sim.digital.controller_step``).
    """

    t_end: float = 10.0
    dt: float = 1e-3
    mode: str = "paper"
    method: str = "dopri5"
    Ts: float | None = None
    clip: float = 100.0
    hoist: bool = True
    save: tuple[str, ...] | None = None
    wiring: str = "published"
    max_delay: int = 0
    measurement: str = "continuous"

    def __post_init__(self):
        d = self.max_delay
        if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or d < 0:
            raise ValueError(f"simulation.max_delay must be an integer >= 0, got {d!r}")
        object.__setattr__(self, "max_delay", int(d))
        if self.mode not in MODES:
            raise ValueError(f"simulation.mode must be one of {MODES}, got {self.mode!r}")
        tableau(self.method)
        for name in ("t_end", "dt", "clip"):
            x = getattr(self, name)
            if not (isinstance(x, (int, float)) and math.isfinite(x) and x > 0):
                raise ValueError(f"simulation.{name} must be a number > 0, got {x!r}")
        if self.Ts is not None:
            if not (isinstance(self.Ts, (int, float)) and math.isfinite(self.Ts) and self.Ts > 0):
                raise ValueError(f"simulation.Ts must be a number > 0, got {self.Ts!r}")
            if self.mode == "paper" and abs(self.Ts - self.dt) > 1e-12 * self.dt:
                raise ValueError("simulation.Ts applies to mode = 'sampled' only (paper: Ts = dt)")
            ratio = self.Ts / self.dt
            if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
                raise ValueError(f"simulation.Ts = {self.Ts} must be a multiple of dt = {self.dt}")
        n = self.t_end / self.period
        if abs(n - round(n)) > 1e-9 * n:
            raise ValueError(
                f"simulation.t_end = {self.t_end} must be a multiple of the step {self.period}"
            )
        if self.measurement not in MEASUREMENTS:
            raise ValueError(
                f"simulation.measurement must be one of {MEASUREMENTS}, got {self.measurement!r}"
            )
        if self.measurement == "held" and self.mode != "sampled":
            raise ValueError(
                "simulation.measurement = 'held' needs mode = 'sampled' (the paper mode's "
                "controller reads a plant signal, SPEC §3)"
            )
        if self.wiring not in WIRINGS:
            raise ValueError(f"simulation.wiring must be one of {WIRINGS}, got {self.wiring!r}")
        if self.save is not None:
            unknown = set(self.save) - set(SIGNAL_NAMES)
            if unknown:
                raise ValueError(f"unknown signals to save {sorted(unknown)}; know {SIGNAL_NAMES}")

    @property
    def period(self) -> float:
        """The time between two scan steps (samples): ``dt`` (paper) or ``Ts`` (sampled)."""
        return self.dt if self.Ts is None else self.Ts

    @property
    def substeps(self) -> int:
        return int(round(self.period / self.dt))

    @property
    def n_steps(self) -> int:
        """Scan steps; the trajectory has ``n_steps + 1`` samples (t = 0 … t_end)."""
        return int(round(self.t_end / self.period))

    @property
    def signals(self) -> tuple[str, ...]:
        """The signals a step returns: ``save``, or every one of ``SIGNAL_NAMES``."""
        return SIGNAL_NAMES if self.save is None else self.save

    def replace(self, **kw) -> SimSettings:
        return dataclasses.replace(self, **kw)


__all__ = ["MEASUREMENTS", "MODES", "SIGNAL_NAMES", "WIRINGS", "SimSettings"]
