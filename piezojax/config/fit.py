r"""Fit configurations (TOML) for ``piezojax fit``: parse, validate, default.

Sections (unknown keys and sections raise :class:`~piezojax.config.ConfigError` naming them):

``[model]`` ``name`` (``force``, ``displacement``, ``oscillator``, or any other model of
``id_models.MODELS``, e.g. those of ``hysteresis_models``), ``method`` (``rk4``,
``dopri5``, ``euler``; default ``rk4``), ``substeps`` (RK steps per sample, default 1),
``sampling`` (``zoh``, ``linear``, ``fourier``; default the model's), ``dtype`` (``float64``
default, or ``float32``).

``[data]`` ``file`` (relative to the configuration's folder; ``--data`` overrides it), ``time``,
``input``, ``output`` (column names; defaults per model, see ``DEFAULT_COLUMNS``),
``time_unit``, ``input_unit``, ``output_unit`` (default the model's units), ``t_start``,
``t_end`` (the fit window [s], default the whole record), ``warmup`` (seconds at the start of the
window simulated but excluded from the loss, default 0).

``[params.NAME]`` ``value`` (initial guess, or the value when fixed), ``lower``, ``upper``
(bounds; ``inf`` allowed), ``fixed`` (bool), ``scale``; keys left out keep the model's default.
``NAME = number`` is short for ``[params.NAME] value = number``.

``[optimizer]`` every field of :class:`~piezojax.identify.FitOptions` except ``method``,
``substeps``, ``sampling``, ``warmup``: ``warm_start_steps``, ``learning_rate``,
``max_iterations``, ``starts``, ``spread``, ``seed``, ``ftol``, ``xtol``, ``gtol``,
``correlation_warning``, ``progress``, ``chunk``.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import tomllib
from typing import Any

from piezojax.config.common import ConfigError
from piezojax.identify.engine import INPUT_SAMPLINGS, FitError, FitOptions, Model, ParamSpec
from piezojax.identify.models import MODELS
from piezojax.sim.integrate import TABLEAUX

#: Default data columns per model (the issue's names).
DEFAULT_COLUMNS = {
    "force": dict(time="time_s", input="voltage_V", output="force_mN"),
    "displacement": dict(time="time_s", input="voltage_V", output="displacement_um"),
    "oscillator": dict(time="time_s", input="force_N", output="displacement_m"),
}


def default_columns(model: Model) -> dict[str, str]:
    """Column names ``NAME_UNIT`` from the model's input and output (``time_s``,
    ``voltage_V``, ``displacement_um`` for the displacement models of ``hysteresis_models``)."""
    return dict(time="time_s", input=f"{model.input_name}_{model.input_unit}",
                output=f"{model.output_name}_{model.output_unit}")  # fmt: skip


_MODEL_KEYS = ("name", "method", "substeps", "sampling", "dtype")
_DATA_KEYS = ("file", "time", "input", "output", "time_unit", "input_unit", "output_unit",
              "t_start", "t_end", "warmup")  # fmt: skip
_PARAM_KEYS = ("value", "lower", "upper", "fixed", "scale")
_OPT_FIELDS = {f.name: f for f in dataclasses.fields(FitOptions)}
_OPT_KEYS = tuple(k for k in _OPT_FIELDS if k not in ("method", "substeps", "sampling", "warmup"))


@dataclasses.dataclass(frozen=True)
class DataSettings:
    """Where the record is and how to read it."""

    file: pathlib.Path | None
    time: str
    input: str
    output: str
    units: dict[str, str]
    t_start: float
    t_end: float


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """A validated fit configuration."""

    model: Model
    specs: dict[str, ParamSpec]
    options: FitOptions
    data: DataSettings
    dtype: str
    raw: dict

    def record(self, path=None, *, window: bool = True):
        """Load the configured record (or ``path``, as ``--data`` does) in the model's units,
        validated by ``records.load_record``; ``window=False`` keeps the whole file instead of
        ``data.t_start <= t < data.t_end``."""
        from piezojax.identify.records import load_record

        d = self.data
        path = d.file if path is None else path
        if path is None:
            raise ConfigError(
                "no data to fit: pass --data FILE.csv or set 'data.file' in the config"
            )
        units = dict(time="s", input=self.model.input_unit, output=self.model.output_unit)
        span = dict(t_start=d.t_start, t_end=d.t_end) if window else {}
        return load_record(path, time=d.time, input=d.input, output=d.output, units=d.units,
                           model_units=units, **span)  # fmt: skip


def _check_keys(section: str, table: Any, allowed) -> dict:
    if not isinstance(table, dict):
        raise ConfigError(f"'{section}' must be a table")
    for k in table:
        if k not in allowed:
            raise ConfigError(f"unknown key '{section}.{k}'; allowed keys in [{section}]: "
                              f"{', '.join(allowed)}")  # fmt: skip
    return table


def _num(key: str, x, *, finite=True) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or (finite and not math.isfinite(x)):
        raise ConfigError(f"'{key}' must be a {'finite ' if finite else ''}number, got {x!r}")
    if math.isnan(x):
        raise ConfigError(f"'{key}' must be a number, got nan")
    return float(x)


def _typed(key: str, x, kind: type):
    if kind is bool:
        if not isinstance(x, bool):
            raise ConfigError(f"'{key}' must be true or false, got {x!r}")
        return x
    if kind is int:
        if isinstance(x, bool) or not isinstance(x, int):
            raise ConfigError(f"'{key}' must be an integer, got {x!r}")
        return x
    if kind is float:
        return _num(key, x)
    if kind is str:
        if not isinstance(x, str):
            raise ConfigError(f"'{key}' must be a string, got {x!r}")
        return x
    return x


def parse_fit_config(raw: dict, base: pathlib.Path | None = None) -> FitConfig:
    """Validate a parsed TOML table; ``base`` is the folder relative data paths start from."""
    _check_keys("<top level>", raw, ("model", "data", "params", "optimizer"))
    m = _check_keys("model", raw.get("model", {}), _MODEL_KEYS)
    if "name" not in m:
        raise ConfigError(f"missing key 'model.name' (one of {', '.join(MODELS)})")
    if m["name"] not in MODELS:
        raise ConfigError(f"'model.name' must be one of {', '.join(MODELS)}, got {m['name']!r}")
    model = MODELS[m["name"]]
    method = m.get("method", "rk4")
    if method not in TABLEAUX:
        raise ConfigError(f"'model.method' must be one of {', '.join(TABLEAUX)}, got {method!r}")
    substeps = _typed("model.substeps", m.get("substeps", 1), int)
    if substeps < 1:
        raise ConfigError(f"'model.substeps' must be >= 1, got {substeps}")
    sampling = m.get("sampling", model.input_sampling)
    if sampling not in INPUT_SAMPLINGS:
        raise ConfigError(f"'model.sampling' must be one of {', '.join(INPUT_SAMPLINGS)}, got "
                          f"{sampling!r}")  # fmt: skip
    dtype = m.get("dtype", "float64")
    if dtype not in ("float64", "float32"):
        raise ConfigError(f"'model.dtype' must be 'float64' or 'float32', got {dtype!r}")

    d = _check_keys("data", raw.get("data", {}), _DATA_KEYS)
    cols = dict(DEFAULT_COLUMNS.get(model.name) or default_columns(model))
    for role in ("time", "input", "output"):
        if role in d:
            cols[role] = _typed(f"data.{role}", d[role], str)
    units = dict(time="s", input=model.input_unit, output=model.output_unit)
    for role in units:
        key = f"{role}_unit"
        if key in d:
            units[role] = _typed(f"data.{key}", d[key], str)
    file = None
    if "file" in d:
        file = pathlib.Path(_typed("data.file", d["file"], str))
        if base is not None and not file.is_absolute():
            file = base / file
    t_start = _num("data.t_start", d.get("t_start", -math.inf), finite=False)
    t_end = _num("data.t_end", d.get("t_end", math.inf), finite=False)
    if not t_start < t_end:
        raise ConfigError(f"'data.t_start' ({t_start}) must be < 'data.t_end' ({t_end})")
    warmup = _num("data.warmup", d.get("warmup", 0.0))
    if warmup < 0:
        raise ConfigError(f"'data.warmup' must be >= 0, got {warmup}")

    specs = model.default_specs()
    params = raw.get("params", {})
    if not isinstance(params, dict):
        raise ConfigError("'params' must be a table of [params.NAME] tables")
    for name, table in params.items():
        if name not in specs:
            raise ConfigError(f"unknown parameter 'params.{name}' for model '{model.name}'; its "
                              f"parameters are {', '.join(model.param_names)}")  # fmt: skip
        if not isinstance(table, dict):
            table = dict(value=table)
        _check_keys(f"params.{name}", table, _PARAM_KEYS)
        s = specs[name]
        kw = dict(value=s.value, lower=s.lower, upper=s.upper, fixed=s.fixed, scale=s.scale)
        for k in ("value", "scale"):
            if k in table:
                kw[k] = _num(f"params.{name}.{k}", table[k])
        for k in ("lower", "upper"):
            if k in table:
                kw[k] = _num(f"params.{name}.{k}", table[k], finite=False)
        if "fixed" in table:
            kw["fixed"] = _typed(f"params.{name}.fixed", table["fixed"], bool)
        spec = ParamSpec(name, **kw)
        try:
            spec.check()
        except FitError as err:
            raise ConfigError(f"[params.{name}]: {err}") from None
        specs[name] = spec

    o = _check_keys("optimizer", raw.get("optimizer", {}), _OPT_KEYS)
    kinds = dict(warm_start_steps=int, learning_rate=float, max_iterations=int, starts=int,
                 spread=float, seed=int, ftol=float, xtol=float, gtol=float,
                 correlation_warning=float, progress=bool, chunk=int)  # fmt: skip
    okw = {k: _typed(f"optimizer.{k}", v, kinds[k]) for k, v in o.items()}
    for k in ("warm_start_steps", "max_iterations", "starts", "chunk"):
        if k in okw and okw[k] < (0 if k == "warm_start_steps" else 1):
            raise ConfigError(f"'optimizer.{k}' must be >= {0 if k == 'warm_start_steps' else 1}")
    for k in ("learning_rate", "ftol", "xtol", "gtol"):
        if k in okw and okw[k] <= 0:
            raise ConfigError(f"'optimizer.{k}' must be > 0, got {okw[k]}")
    options = FitOptions(method=method, substeps=substeps, sampling=sampling, warmup=warmup,
                         **okw)  # fmt: skip
    data = DataSettings(file, cols["time"], cols["input"], cols["output"], units, t_start, t_end)
    return FitConfig(model, specs, options, data, dtype, raw)


def load_fit_config(path: str | pathlib.Path) -> FitConfig:
    """Read and validate a fit configuration file."""
    path = pathlib.Path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not a UTF-8 text file (byte {err.start} cannot be decoded); "
                          "a fit configuration is TOML text") from None  # fmt: skip
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from None
    return parse_fit_config(raw, base=path.resolve().parent)


def peek_fit_dtype(path: str | pathlib.Path) -> str:
    """``[model] dtype`` without validating (default float64)."""
    try:
        raw = tomllib.loads(pathlib.Path(path).read_text())
        d = raw.get("model", {}).get("dtype", "float64")
        return d if isinstance(d, str) else "float64"
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, AttributeError):
        return "float64"


__all__ = ["DEFAULT_COLUMNS", "DataSettings", "FitConfig", "load_fit_config", "parse_fit_config"]
