"""The scenario distribution of a study's configuration (``[sweep.scenarios]``,
``[tune.scenarios]``), parsed into a ``studies.scenarios.ScenarioDistribution``. Unknown keys
and bad values raise ``ConfigError`` naming the key."""

from __future__ import annotations

import dataclasses

from piezojax.config.common import ConfigError, check_keys, integer, number
from piezojax.models.params import PHYSICAL_NAMES
from piezojax.studies.scenarios import DisturbanceFamily, PlantUncertainty, ScenarioDistribution

_SCENARIO_KEYS = ("noise_std", "initial_error", "delay_max", "disturbance", "plant")
_FAMILY_KEYS = {f.name for f in dataclasses.fields(DisturbanceFamily)} - {"kind"}
_PLANT_KEYS = ("uncertainty", "sets", "source", "names", "model_follows_set")


def distribution_from_table(table: dict, where: str = "scenarios") -> ScenarioDistribution:
    """A ``ScenarioDistribution`` from a TOML table (``ConfigError`` naming the key)::

    noise_std = 0.01          # measurement noise [mN]
    delay_max = 5             # sensor delay ~ U{0, ..., 5} sample periods
    initial_error = 0.5       # e(0) ~ U(-0.5 l, 0.5 l); or [-0.9, -0.2]: U(-0.9 l, -0.2 l)
    [<where>.disturbance]     # family = "fixed" | "paper" | "sines" | "pulses" | "noise" |
    family = "paper"          #   "mixed", and that family's DisturbanceFamily fields
    gain = [0.5, 3.0]
    [<where>.plant]
    uncertainty = 0.2         # ±20 % uniform on each parameter in `names`
    sets = [1, 2, 3, 4]       # Table I sets drawn uniformly (default: the config's plant)
    """
    table = dict(check_keys(where, table, _SCENARIO_KEYS))
    try:
        dist = dict(check_keys(f"{where}.disturbance", table.get("disturbance", {}),
                               ("family", *sorted(_FAMILY_KEYS))))  # fmt: skip
        kind = dist.pop("family", "fixed")
        for k, v in dist.items():
            if isinstance(v, list):
                dist[k] = tuple(v)
        family = DisturbanceFamily(kind=kind, **dist)
        pl = check_keys(f"{where}.plant", table.get("plant", {}), _PLANT_KEYS)
        plant = PlantUncertainty(
            relative=number(f"{where}.plant", "uncertainty", pl.get("uncertainty", 0.0)),
            sets=tuple(pl.get("sets", ())),
            source=pl.get("source", "table"),
            names=tuple(pl.get("names", PHYSICAL_NAMES)),
            model_follows_set=bool(pl.get("model_follows_set", False)),
        )
        ie = table.get("initial_error")
        return ScenarioDistribution(
            disturbance=family,
            plant=plant,
            noise_std=number(where, "noise_std", table.get("noise_std", 0.0)),
            initial_error=ie if isinstance(ie, list) else None if ie is None else float(ie),
            delay_max=integer(where, "delay_max", table.get("delay_max", 0), 0),
        )
    except ConfigError:
        raise
    except (TypeError, ValueError) as err:
        raise ConfigError(f"[{where}]: {err}") from None
