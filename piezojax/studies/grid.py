r"""A sweep's grid and scenario ``i`` of it: the ``SweepSpec``, the names a grid axis may set,
and the scenario a (seed, index) pair stands for.

``evaluate_one(seed, index, spec, ...)`` is scenario ``index`` of a sweep (``vmap``-ed by the
chunk function, ``studies.chunks.make_chunk_fn``): grid cell ``index // draws`` and random draw
``index % draws`` (common random numbers: draw ``r`` is the same in every cell, which makes maps
smooth and cell-to-cell comparisons paired), drawn from ``fold_in(PRNGKey(seed), index %
draws)``; its figures of merit are ``sim.run.online_metrics``' and its design conditions
(SPEC §1, §2, §5) are recorded as outcomes. ``reproduce`` gives any scenario back as a ``Draw``
that ``simulate`` re-runs.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
from jax import Array

from piezojax._pytree import replace
from piezojax.models.params import PHYSICAL_NAMES, PUBLISHED_FILE, TABLE_I
from piezojax.sim.loop import LoopParams, Scenario
from piezojax.sim.run import online_metrics
from piezojax.sim.settings import SimSettings
from piezojax.studies.fit_plants import plant_dtype, plant_parameters
from piezojax.studies.scenarios import (
    Draw,
    ScenarioDistribution,
    draw,
    noise_sequence,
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
        # plants without the classical B, Gamma (drive plants of fits): not shown to hold
        lemma5_holds=P_.B > jnp.abs(P_.Gamma) if hasattr(P_, "Gamma") else jnp.asarray(False),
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
    return tuple(f.name for f in dataclasses.fields(d)
                 if not f.metadata.get("static") and np.ndim(getattr(d, f.name)) == 0)  # fmt: skip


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
    dtype = plant_dtype(params.plant)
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
    dtype = plant_dtype(d.params.plant)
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
    for n in plant_parameters(d.params.plant):  # the nine of the classical plant
        if jnp.ndim(getattr(d.params.plant, n)) == 0:
            out[f"plant.{n}"] = getattr(d.params.plant, n)
    if hasattr(d.scenario.disturbance, "gain"):
        out["disturbance.gain"] = d.scenario.disturbance.gain
    out["initial.f"] = d.scenario.f0
    out["noise.std"] = d.noise_std
    out["sensor.delay"] = d.delay
    return out


def with_max_delay(settings: SimSettings, spec: SweepSpec) -> SimSettings:
    """``settings`` with ``max_delay`` at least the sweep's longest sensor delay."""
    if spec.max_delay > settings.max_delay:
        return settings.replace(max_delay=spec.max_delay)
    return settings


def reproduce(spec: SweepSpec, params: LoopParams, scenario: Scenario, settings: SimSettings,
              index: int) -> tuple[Draw, Array | None]:  # fmt: skip
    """Scenario ``index`` of a sweep as a ``Draw`` and its measurement noise (the ``noise``
    argument of ``simulate``, ``None`` if the sweep has none): re-simulate any row of
    ``sweep.csv`` with ``simulate(d.params, d.scenario, with_max_delay(settings, spec), noise,
    delay=int(d.delay))``."""
    settings = with_max_delay(settings, spec)
    cells = jnp.asarray(spec.cell_values(), plant_dtype(params.plant))
    d = scenario_draw(spec.seed, jnp.asarray(index, jnp.int32), spec, params, scenario,
                      settings, cells)  # fmt: skip
    noise = noise_sequence(d, settings.n_steps + 1) if spec.noise_active else None
    return d, noise
