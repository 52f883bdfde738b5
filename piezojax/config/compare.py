r"""Compare configurations (TOML) for ``piezojax compare``: parse, validate, default.

A comparison (``piezojax.identify.compare``) is one compare file, or a list of fit
configurations (``config.fit``) given on the command line, whose held-out window is then the
default one. A compare file has one table:

``[compare]`` ``configs`` (list of fit-configuration paths, relative to the file), ``labels``
(optional, one per config; default the config's file stem), ``test_start``, ``test_end`` [s]
(the held-out window; default: from the latest fit window's end to the end of the record),
``data`` (optional record path overriding every config's ``[data] file``).

Errors (:class:`~piezojax.config.common.ConfigError`) name the file and the key.
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Sequence

from piezojax.config.common import ConfigError, check_keys, number
from piezojax.config.fit import FitConfig, load_fit_config, read_config

_COMPARE_KEYS = ("configs", "labels", "test_start", "test_end", "data")


@dataclasses.dataclass(frozen=True)
class ModelEntry:
    """One model of a comparison: its table label, its fit configuration and where it came from."""

    label: str
    config: FitConfig
    path: pathlib.Path | None = None


@dataclasses.dataclass(frozen=True)
class CompareSpec:
    """A validated comparison: the models, the held-out window [s] and an optional data path."""

    entries: tuple[ModelEntry, ...]
    test_start: float | None = None
    test_end: float | None = None
    data: pathlib.Path | None = None


def _compare_table(raw: dict, path: pathlib.Path):
    """The fit-config files, labels, held-out window and data path of a compare file's table."""
    base = path.resolve().parent
    extra = [k for k in raw if k != "compare"]
    if extra:
        raise ConfigError(f"{path}: unknown section '{extra[0]}' (a compare file has only "
                          "[compare])")  # fmt: skip
    c = check_keys("compare", raw["compare"], _COMPARE_KEYS)
    configs = c.get("configs")
    if not isinstance(configs, list) or not configs or not all(isinstance(x, str) for x in configs):
        raise ConfigError("'compare.configs' must be a non-empty list of fit-config paths")
    labels = c.get("labels")
    if labels is not None and (
        not isinstance(labels, list)
        or len(labels) != len(configs)
        or not all(isinstance(x, str) for x in labels)
    ):
        raise ConfigError("'compare.labels' must be a list of strings, one per config")
    files = [base / x if not pathlib.Path(x).is_absolute() else pathlib.Path(x)
             for x in configs]  # fmt: skip
    t0 = number("compare", "test_start", c["test_start"]) if "test_start" in c else None
    t1 = number("compare", "test_end", c["test_end"]) if "test_end" in c else None
    data = None
    if "data" in c:
        if not isinstance(c["data"], str):
            raise ConfigError(f"'compare.data' must be a string, got {c['data']!r}")
        data = pathlib.Path(c["data"])
        data = data if data.is_absolute() else base / data
    return files, labels, t0, t1, data


def _entry(f: pathlib.Path, label: str) -> ModelEntry:
    """The model of fit configuration ``f``; its errors name the file once."""
    if not f.is_file():
        raise ConfigError(f"fit configuration not found: {f}")
    try:
        cfg = load_fit_config(f)
    except ConfigError as err:
        msg = str(err)  # named once: load_fit_config's file errors start with the path
        raise ConfigError(msg if msg.startswith(f"{f}: ") else f"{f}: {msg}") from None
    return ModelEntry(label, cfg, f)


def load_compare_config(paths: Sequence[str | pathlib.Path]) -> CompareSpec:
    """A comparison from one compare file (a ``[compare]`` table) or from a list of fit
    configurations (then the held-out window is the default one). Errors name the culprit."""
    paths = [pathlib.Path(p) for p in paths]
    if not paths:
        raise ConfigError("no configuration given")
    raws = [read_config(p, "a compare or fit configuration") for p in paths]
    if len(paths) == 1 and "compare" in raws[0]:
        files, labels, t0, t1, data = _compare_table(raws[0], paths[0])
    else:
        for p, raw in zip(paths, raws, strict=True):
            if "compare" in raw:
                raise ConfigError(f"{p}: a compare file must be given alone")
        files, labels, t0, t1, data = paths, None, None, None, None
    entries = [_entry(f, labels[i] if labels else f.stem) for i, f in enumerate(files)]
    names = [e.label for e in entries]
    if len(set(names)) != len(names):
        raise ConfigError(f"labels must be unique, got {names}")
    if t0 is not None and t1 is not None and not t0 < t1:
        raise ConfigError(f"'compare.test_start' ({t0}) must be < 'compare.test_end' ({t1})")
    return CompareSpec(tuple(entries), t0, t1, data)


__all__ = ["CompareSpec", "ModelEntry", "load_compare_config"]
