"""What every configuration parser shares: the error type, key checking, number parsing and reading
TOML. Each message names the key and says how to fix it; this module holds the one wording of
each check, so that every section family reads the same."""

from __future__ import annotations

import math
import pathlib
import tomllib
from typing import Any


class ConfigError(ValueError):
    """A configuration that cannot be run; the message names the key and says how to fix it."""


def check_keys(section: str, table: Any, allowed) -> dict:
    """``table`` if it is a table whose keys are all in ``allowed``, else ``ConfigError``
    ("unknown key 'section.k'; allowed keys in [section]: ...", or "'section' must be a table")."""
    if not isinstance(table, dict):
        raise ConfigError(f"'{section}' must be a table")
    for k in table:
        if k not in allowed:
            raise ConfigError(
                f"unknown key '{section}.{k}'; allowed keys in [{section}]: {', '.join(allowed)}"
            )
    return table


def number(section: str, key: str, x, *, positive=False, nonnegative=False) -> float:
    """``x`` as a float, or ``ConfigError``: "'section.key' must be a finite number" (NaN and
    infinities included), "must be > 0" (``positive``), "must be >= 0" (``nonnegative``). The
    one wording of every number check of the configuration layer."""
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        raise ConfigError(f"'{section}.{key}' must be a finite number, got {x!r}")
    if positive and x <= 0:
        raise ConfigError(f"'{section}.{key}' must be > 0, got {x!r}")
    if nonnegative and x < 0:
        raise ConfigError(f"'{section}.{key}' must be >= 0, got {x!r}")
    return float(x)


def integer(section: str, key: str, x, low: int = 0) -> int:
    """``x`` if it is an integer >= ``low``, else ``ConfigError`` "'section.key' must be an
    integer >= low" (the one wording of every integer check, whatever the bound)."""
    if isinstance(x, bool) or not isinstance(x, int) or x < low:
        raise ConfigError(f"'{section}.{key}' must be an integer >= {low}, got {x!r}")
    return x


def read_toml(path: str | pathlib.Path) -> dict:
    """The TOML mapping of a file (``ConfigError`` if it is missing or not valid TOML)."""
    path = pathlib.Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path} is not valid TOML: {err}") from None
