"""Attack configurations (TOML) for ``piezojax attack``: a simulate configuration plus
``[attack]``, parsed into the base ``Config`` and a ``studies.attack.AttackSpec``. Unknown keys
and bad values raise ``ConfigError`` naming the key."""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np

from piezojax.config.common import ConfigError, check_keys
from piezojax.config.simulation import Config, parse_config
from piezojax.studies.attack import AttackSpec, check_attack

#: The keys of ``[attack]``: the fields of ``AttackSpec``, and whether to compare with random
#: search.
ATTACK_KEYS = (*(f.name for f in dataclasses.fields(AttackSpec)), "random_search")


def parse_attack_config(
    raw: dict, base: pathlib.Path | None = None
) -> tuple[Config, AttackSpec, bool]:
    """The base ``Config`` (every section but ``[attack]``), an ``AttackSpec`` from ``[attack]``
    (keys: the fields of ``piezojax.AttackSpec``, plus ``random_search = true|false``) and
    whether to run the random-search comparison. ``base``: the folder that relative ``fit``
    paths start from (the configuration file's)."""
    raw = dict(raw)
    if "attack" not in raw:
        raise ConfigError(
            "missing section [attack] (an attack config is a simulate config plus it)"
        )
    at = dict(check_keys("attack", raw.pop("attack"), ATTACK_KEYS))
    rs = at.pop("random_search", True)
    if not isinstance(rs, bool):
        raise ConfigError(f"'attack.random_search' must be true or false, got {rs!r}")
    config = parse_config(raw, base)  # any true plant: the attack shapes the disturbance only
    try:
        spec = AttackSpec(**at)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"[attack]: {err}") from None
    try:  # knots within the horizon, starts that fit in memory
        check_attack(spec, config.settings, np.dtype(config.dtype).itemsize)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    return config, spec, rs
