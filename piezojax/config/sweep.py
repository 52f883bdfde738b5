"""Sweep configurations (TOML) for ``piezojax sweep``: a simulate configuration plus ``[sweep]``,
parsed into the base ``Config`` and a ``studies.grid.SweepSpec``. Unknown keys and bad values
raise ``ConfigError`` naming the key."""

from __future__ import annotations

import dataclasses
import math
import pathlib

import numpy as np

from piezojax.config.common import ConfigError, integer, number
from piezojax.config.scenarios import distribution_from_table
from piezojax.config.simulation import Config, split_config
from piezojax.studies.fit_plants import FittedPlantUncertainty, is_classical, plant_parameters
from piezojax.studies.grid import SweepSpec, check_grid_name
from piezojax.studies.scenarios import ScenarioDistribution

_SWEEP_KEYS = ("seed", "draws", "chunk", "memory_mb", "beta", "block", "axis", "scenarios")
_AXIS_KEYS = ("name", "values", "start", "stop", "num", "log")


def _axis_from_table(i: int, t: dict) -> tuple[str, tuple[float, ...]]:
    where = f"sweep.axis[{i}]"
    # not check_keys: an entry of a list is named by its index, which that check's
    # "[section]" wording cannot hold (and tools/gen_config_reference.py reads this list)
    for k in t:
        if k not in _AXIS_KEYS:
            raise ConfigError(f"unknown key '{where}.{k}'; allowed: {', '.join(_AXIS_KEYS)}")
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
        num = integer(where, "num", t["num"], 1)
        start, stop = number(where, "start", t["start"]), number(where, "stop", t["stop"])
        if t.get("log", False):
            if start <= 0 or stop <= 0:
                raise ConfigError(f"'{where}': log spacing needs start, stop > 0")
            vals = np.geomspace(start, stop, num).tolist()
        else:
            vals = np.linspace(start, stop, num).tolist()
    for v in vals:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"'{where}' values must be finite numbers, got {v!r}")
    return str(t["name"]), tuple(float(v) for v in vals)


def scenario_distribution(table: dict, where: str, plant) -> ScenarioDistribution:
    """``config.scenarios.distribution_from_table`` of ``[<where>]`` around the true ``plant``.
    Around a plant that is not the classical one (a fit's, ``studies.fit_plants``), the plant
    uncertainty perturbs that plant's own parameters: ``[<where>.plant] names`` absent: all of
    them; given: names the plant has (``ConfigError`` listing them); ``sets`` and
    ``model_follows_set``: ``ConfigError`` saying why."""
    if is_classical(plant) or not isinstance(table, dict):
        return distribution_from_table(table, where)
    pl = table.get("plant", {})
    names = pl.get("names") if isinstance(pl, dict) else None
    if isinstance(pl, dict) and "names" in pl:  # the fitted plant's names, checked below
        table = dict(table, plant={k: v for k, v in pl.items() if k != "names"})
    dist = distribution_from_table(table, where)
    if names is not None and not (
        isinstance(names, list) and all(isinstance(n, str) for n in names)
    ):
        raise ConfigError(f"'{where}.plant.names' must be a list of parameter names, got {names!r}")
    try:
        unc = FittedPlantUncertainty.create(plant, dist.plant.relative, names,
                                            sets=dist.plant.sets,
                                            model_follows_set=dist.plant.model_follows_set)  # fmt: skip
    except ValueError as err:
        raise ConfigError(f"[{where}.plant]: {err}") from None
    return dataclasses.replace(dist, plant=unc)


def _check_fitted_axis(name: str, plant) -> bool:
    """For a true plant that is not the classical one: ``ConfigError`` for a grid axis that
    would replace it by a Table I set or names a parameter it has not (or a vector one); whether
    ``name`` is one of its parameters (then not ``check_grid_name``'s, which knows the nine)."""
    section, _, key = name.partition(".")
    kind = type(plant).__name__
    if key == "set" and section in ("plant", "params"):
        raise ConfigError(f"grid axis {name!r} would replace the true {kind} plant (from its fit) "
                          "by a Table I set: sweep the fitted plant's own parameters instead")  # fmt: skip
    if section != "plant":
        return False
    scalars = [n for n in plant_parameters(plant) if np.ndim(getattr(plant, n)) == 0]
    if key not in scalars:
        raise ConfigError(f"grid axis {name!r}: the true {kind} plant has no scalar parameter "
                          f"{key!r}; its scalar parameters are {', '.join(scalars)}")  # fmt: skip
    return True


def parse_sweep_config(raw: dict, base: pathlib.Path | None = None) -> tuple[Config, SweepSpec]:
    """Split a sweep configuration into the base ``Config`` (every section but ``[sweep]``,
    parsed by ``config.simulation.parse_config``) and a ``SweepSpec`` from ``[sweep]``::

        [sweep]
        seed = 0
        draws = 1000             # random draws per grid cell
        memory_mb = 512          # chunk size from a memory budget (or chunk = 1024)
        [[sweep.axis]]           # up to two axes; every combination is swept
        name = "disturbance.gain"
        values = [1.0, 3.0]      # or start, stop, num (and log = true)
        [sweep.scenarios]        # config.scenarios.distribution_from_table
        ...

    ``base``: the folder that relative ``fit`` paths start from (the configuration file's).
    """
    config, sw = split_config(raw, "sweep", _SWEEP_KEYS, "a sweep config", base)
    plant = config.params.plant
    dist = scenario_distribution(sw.get("scenarios", {}), "sweep.scenarios", plant)
    axes_t = sw.get("axis", [])
    if isinstance(axes_t, dict):
        axes_t = [axes_t]
    axes = tuple(_axis_from_table(i, t) for i, t in enumerate(axes_t))
    for name, _ in axes:
        if not is_classical(plant) and _check_fitted_axis(name, plant):
            continue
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
