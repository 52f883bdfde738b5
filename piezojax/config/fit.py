r"""Fit configurations (TOML) for ``piezojax fit``: parse, validate, default.

Sections (unknown keys and sections raise :class:`~piezojax.config.ConfigError` naming them):

``[model]`` ``name`` (``force``, ``displacement``, ``oscillator``, or any other model of
``piezojax.identify.models.MODELS``, e.g. those of ``piezojax.identify.hysteresis``), ``method`` (``rk4``,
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

``[optimizer]`` every field of :class:`~piezojax.identify.model.FitOptions` except ``method``,
``substeps``, ``sampling``, ``warmup``: ``warm_start_steps``, ``learning_rate``,
``max_iterations``, ``starts``, ``spread``, ``seed``, ``ftol``, ``xtol``, ``gtol``,
``correlation_warning``, ``progress``, ``chunk``.

Key and number checks are those of ``config.common``; ``read_config`` reads a fit or compare
configuration file (UTF-8 TOML, its errors naming the file).
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import tomllib

from piezojax.config.common import ConfigError, check_keys, integer, number
from piezojax.identify.model import INPUT_SAMPLINGS, FitError, FitOptions, Model, ParamSpec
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
    ``voltage_V``, ``displacement_um`` for the displacement models of
    ``piezojax.identify.hysteresis``)."""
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


def _bound(section: str, key: str, x) -> float:
    """A number that may be infinite (a bound, a window's end), or ``ConfigError``."""
    if isinstance(x, bool) or not isinstance(x, (int, float)) or math.isnan(x):
        raise ConfigError(f"'{section}.{key}' must be a number, got {x!r}")
    return float(x)


def _flag(section: str, key: str, x) -> bool:
    if not isinstance(x, bool):
        raise ConfigError(f"'{section}.{key}' must be true or false, got {x!r}")
    return x


def _text(section: str, key: str, x) -> str:
    if not isinstance(x, str):
        raise ConfigError(f"'{section}.{key}' must be a string, got {x!r}")
    return x


#: How each ``[optimizer]`` key is checked: integers with their lower bound, positive numbers,
#: numbers, and the flag.
_OPT_INTEGERS = dict(warm_start_steps=0, max_iterations=1, starts=1, seed=0, chunk=1)
_OPT_POSITIVE = ("learning_rate", "ftol", "xtol", "gtol")


def _optimizer_value(k: str, v):
    if k in _OPT_INTEGERS:
        return integer("optimizer", k, v, _OPT_INTEGERS[k])
    if k == "progress":
        return _flag("optimizer", k, v)
    return number("optimizer", k, v, positive=k in _OPT_POSITIVE)


def _model_section(m: dict):
    """The model, integrator, substeps, input sampling and dtype of ``[model]``."""
    if "name" not in m:
        raise ConfigError(f"missing key 'model.name' (one of {', '.join(MODELS)})")
    if m["name"] not in MODELS:
        raise ConfigError(f"'model.name' must be one of {', '.join(MODELS)}, got {m['name']!r}")
    model = MODELS[m["name"]]
    method = m.get("method", "rk4")
    if method not in TABLEAUX:
        raise ConfigError(f"'model.method' must be one of {', '.join(TABLEAUX)}, got {method!r}")
    substeps = integer("model", "substeps", m.get("substeps", 1), 1)
    sampling = m.get("sampling", model.input_sampling)
    if sampling not in INPUT_SAMPLINGS:
        raise ConfigError(f"'model.sampling' must be one of {', '.join(INPUT_SAMPLINGS)}, got "
                          f"{sampling!r}")  # fmt: skip
    dtype = m.get("dtype", "float64")
    if dtype not in ("float64", "float32"):
        raise ConfigError(f"'model.dtype' must be 'float64' or 'float32', got {dtype!r}")
    return model, method, substeps, sampling, dtype


def _data_section(d: dict, model: Model, base: pathlib.Path | None):
    """The ``DataSettings`` and the warm-up [s] of ``[data]``."""
    cols = dict(DEFAULT_COLUMNS.get(model.name) or default_columns(model))
    for role in ("time", "input", "output"):
        if role in d:
            cols[role] = _text("data", role, d[role])
    units = dict(time="s", input=model.input_unit, output=model.output_unit)
    for role in units:
        key = f"{role}_unit"
        if key in d:
            units[role] = _text("data", key, d[key])
    file = None
    if "file" in d:
        file = pathlib.Path(_text("data", "file", d["file"]))
        if base is not None and not file.is_absolute():
            file = base / file
    t_start = _bound("data", "t_start", d.get("t_start", -math.inf))
    t_end = _bound("data", "t_end", d.get("t_end", math.inf))
    if not t_start < t_end:
        raise ConfigError(f"'data.t_start' ({t_start}) must be < 'data.t_end' ({t_end})")
    warmup = number("data", "warmup", d.get("warmup", 0.0), nonnegative=True)
    data = DataSettings(file, cols["time"], cols["input"], cols["output"], units, t_start, t_end)
    return data, warmup


def _param_spec(s: ParamSpec, table) -> ParamSpec:
    """``s`` with the keys of ``[params.NAME]`` (or ``NAME = number``) applied, checked."""
    name = s.name
    section = f"params.{name}"
    if not isinstance(table, dict):
        table = dict(value=table)
    check_keys(section, table, _PARAM_KEYS)
    kw = dict(value=s.value, lower=s.lower, upper=s.upper, fixed=s.fixed, scale=s.scale)
    for k in ("value", "scale"):
        if k in table:
            kw[k] = number(section, k, table[k])
    for k in ("lower", "upper"):
        if k in table:
            kw[k] = _bound(section, k, table[k])
    if "fixed" in table:
        kw["fixed"] = _flag(section, "fixed", table["fixed"])
    spec = ParamSpec(name, **kw)
    try:
        spec.check()
    except FitError as err:
        raise ConfigError(f"[params.{name}]: {err}") from None
    return spec


def _params_section(params, model: Model) -> dict[str, ParamSpec]:
    """The model's default specs with ``[params]`` applied."""
    specs = model.default_specs()
    if not isinstance(params, dict):
        raise ConfigError("'params' must be a table of [params.NAME] tables")
    for name, table in params.items():
        if name not in specs:
            raise ConfigError(f"unknown parameter 'params.{name}' for model '{model.name}'; its "
                              f"parameters are {', '.join(model.param_names)}")  # fmt: skip
        specs[name] = _param_spec(specs[name], table)
    return specs


def parse_fit_config(raw: dict, base: pathlib.Path | None = None) -> FitConfig:
    """Validate a parsed TOML table; ``base`` is the folder relative data paths start from."""
    check_keys("<top level>", raw, ("model", "data", "params", "optimizer"))
    m = check_keys("model", raw.get("model", {}), _MODEL_KEYS)
    model, method, substeps, sampling, dtype = _model_section(m)
    d = check_keys("data", raw.get("data", {}), _DATA_KEYS)
    data, warmup = _data_section(d, model, base)
    specs = _params_section(raw.get("params", {}), model)
    o = check_keys("optimizer", raw.get("optimizer", {}), _OPT_KEYS)
    okw = {k: _optimizer_value(k, v) for k, v in o.items()}
    options = FitOptions(method=method, substeps=substeps, sampling=sampling, warmup=warmup,
                         **okw)  # fmt: skip
    return FitConfig(model, specs, options, data, dtype, raw)


def read_config(path: str | pathlib.Path, what: str = "a fit configuration") -> dict:
    """The TOML mapping of a configuration file, or ``ConfigError`` naming the file once when
    it is not UTF-8 text or not valid TOML (``what`` says what the file should be)."""
    return read_config_bytes(path, what)[0]


def read_config_bytes(path: str | pathlib.Path,
                      what: str = "a fit configuration") -> tuple[dict, bytes]:  # fmt: skip
    """``read_config`` and the file's bytes, the file read once (a pipe works too)."""
    path = pathlib.Path(path)
    source = path.read_bytes()
    try:
        return tomllib.loads(source.decode("utf-8")), source
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not a UTF-8 text file (byte {err.start} cannot be decoded); "
                          f"{what} is TOML text") from None  # fmt: skip
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from None


def load_fit_config(path: str | pathlib.Path) -> FitConfig:
    """Read and validate a fit configuration file."""
    path = pathlib.Path(path)
    return parse_fit_config(read_config(path), base=path.resolve().parent)


def fit_dtype_of(raw: dict) -> str:
    """``[model] dtype`` of a parsed file without validating (default float64)."""
    m = raw.get("model", {})
    d = m.get("dtype", "float64") if isinstance(m, dict) else "float64"
    return d if isinstance(d, str) else "float64"


def peek_fit_dtype(path: str | pathlib.Path) -> str:
    """``[model] dtype`` of a file without validating (default float64)."""
    try:
        return fit_dtype_of(tomllib.loads(pathlib.Path(path).read_text()))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return "float64"


__all__ = ["DEFAULT_COLUMNS", "DataSettings", "FitConfig", "load_fit_config", "parse_fit_config",
           "peek_fit_dtype", "fit_dtype_of", "read_config", "read_config_bytes"]  # fmt: skip
