"""TOML configurations: parse, validate and turn into the loop's pytrees.

Sections and keys are named after SPEC.md's symbols (the README documents every key):
``[plant]`` (``set``, ``source``, or ``alpha1 alpha2 d_p p c_ob k_ob A B Gamma``; with ``set``
the named keys override the set's values; or ``fit`` = a fit.json, relative to the
configuration file's folder, with the gauges that fit needs, ``identify.plant``), ``[model]``
(same keys; what the observer and controller assume, default = the plant), ``[observer]``
(``theta l_o k_o`` or ``K3`` in place of ``k_o``), ``[controller]`` (``kind feedback l k1 k2 L1
M1 L2 M2 k_p k_i beta alpha sign_eps``), ``[reference]`` and ``[disturbance]`` (``kind`` and
that kind's keys), ``[initial]`` (``f h f_hat h_hat delta_hat allow_outside_barrier``),
``[simulation]`` (``t_end dt mode method Ts dtype clip measurement checkpoint remat_step
forward_sensitivity_max forward_sensitivity_width``; the last four build ``Config.gradient``,
the gradient strategy, ``gradients.strategy.from_settings``). Unknown keys and missing required
keys raise ``ConfigError`` naming the key.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Any

import jax
import jax.numpy as jnp

from piezojax.config.common import ConfigError, check_keys, number, read_toml
from piezojax.gradients.strategy import Auto, Strategy, from_settings
from piezojax.identify.plant import (
    FitPlantError,
    fit_record,
    is_classical,
    plant_from_fit,
    plant_keys,
    read_fit,
)
from piezojax.models.controllers import (
    CONTROLLER_KINDS,
    FEEDBACKS,
    GAIN_NAMES,
    ControllerGains,
    check_controller,
)
from piezojax.models.observer import ObserverGains, check_observer, k_o_for_K3
from piezojax.models.params import (
    PHYSICAL_NAMES,
    GeneralizedPlantParams,
    PlantParams,
    check_plant,
    parameter_set,
)
from piezojax.models.signals import Constant, PaperDisturbance, Squdel, Step, SumOfSines
from piezojax.sim.digital import check_digital
from piezojax.sim.integrate import TABLEAUX
from piezojax.sim.loop import LoopParams, Scenario
from piezojax.sim.settings import MODES, SimSettings

SECTIONS = ("plant", "model", "observer", "controller", "reference", "disturbance", "initial",
            "simulation")  # fmt: skip

#: Signal kinds: (class, required keys, optional keys with defaults).
SIGNALS: dict[str, tuple[type, tuple[str, ...], dict[str, Any]]] = {
    "squdel": (Squdel, ("omega", "kappa"), dict(amplitude=1.0, offset=1.0)),
    "constant": (Constant, ("level",), {}),
    "step": (Step, ("time", "initial", "final"), {}),
    "sines": (SumOfSines, ("amplitudes", "omegas"), dict(phases=None, offset=0.0)),
    "paper": (PaperDisturbance, ("gain",), {}),
    "none": (Constant, (), dict(level=0.0)),
}
REFERENCE_KINDS = ("squdel", "constant", "step", "sines")
DISTURBANCE_KINDS = ("paper", "constant", "step", "sines", "none")

_SIM_KEYS = dict(t_end=10.0, dt=1e-3, mode="paper", method="dopri5", Ts=None, dtype="float64",
                 clip=100.0, checkpoint=False, remat_step=True,
                 forward_sensitivity_max=None, forward_sensitivity_width=None,
                 measurement="continuous")  # fmt: skip
_INITIAL_KEYS = dict(f=1.5, h=2.0, f_hat=0.0, h_hat=0.0, delta_hat=0.0, allow_outside_barrier=False)


@dataclasses.dataclass(frozen=True)
class Config:
    """A validated configuration: the loop's pytrees, its static settings, the raw TOML, the
    gradient strategy of its ``[simulation]`` gradient keys (``gradient=`` of ``simulate``) and
    the fit files its plant and model came from (``fits``: section name to
    ``identify.plant.fit_record``, path and sha256 among them; empty without ``fit`` keys)."""

    params: LoopParams
    scenario: Scenario
    settings: SimSettings
    dtype: str
    raw: dict
    gradient: Strategy = Auto()
    fits: dict = dataclasses.field(default_factory=dict)


def _fit_path(section: str, value, base: pathlib.Path | None) -> pathlib.Path:
    """``[section] fit`` as a path, relative ones from ``base`` (the configuration's folder)."""
    if not isinstance(value, str) or not value.strip():
        raise ConfigError(f"'{section}.fit' must be the path of a fit.json (a string), got "
                          f"{value!r}")  # fmt: skip
    path = pathlib.Path(value)
    return path if base is None or path.is_absolute() else pathlib.Path(base) / path


def _fitted_plant(section: str, table: dict, dtype, base, h0: float):
    """The plant of ``[section] fit`` (``identify.plant``) and its record for the outputs: the
    fit's model decides which keys beside ``fit`` the table needs (its gauges, or the object
    and the compliance); the rest of the plant comes from the fit."""
    for k in ("set", "source"):
        if k in table:
            raise ConfigError(f"give either '{section}.fit' or '{section}.{k}', not both")
    try:
        fit = read_fit(_fit_path(section, table["fit"], base))
    except FitPlantError as err:  # the message names the file
        raise ConfigError(f"'{section}.fit': {err}") from None
    try:
        keys = plant_keys(fit.model)
    except FitPlantError as err:
        raise ConfigError(f"'{section}.fit' = {fit.path}: {err}") from None
    allowed = ("fit", *(g.name for g in keys))
    for k in table:
        if k not in allowed:
            raise ConfigError(
                f"unknown key '{section}.{k}' with a '{fit.model}' fit (the fit gives the rest "
                f"of the plant); allowed keys in [{section}] with it: {', '.join(allowed)}"
            )
    values = {}
    for g in keys:
        if g.name in table:
            values[g.name] = number(section, g.name, table[g.name], positive=not g.zero_ok,
                                    nonnegative=True)  # fmt: skip
        elif g.default is None:
            raise ConfigError(f"missing key '{section}.{g.name}' [{g.unit}] for the "
                              f"'{fit.model}' fit of {fit.path}: {g.why}")  # fmt: skip
    try:
        P = plant_from_fit(fit, values, h0=h0, dtype=dtype)
    except FitPlantError as err:
        raise ConfigError(f"'{section}.fit' = {fit.path}: {err}") from None
    try:
        if isinstance(P, (PlantParams, GeneralizedPlantParams)):
            check_plant(P, section)
    except ValueError as err:
        given = ", ".join(f"{k} = {v:g}" for k, v in values.items()) or "the defaults"
        raise ConfigError(f"'{section}.fit' = {fit.path}: {err} (the '{fit.model}' fit with "
                          f"{given}: change those values or refit)") from None  # fmt: skip
    return P, fit_record(fit, values)


#: What the observer and controller can assume, and what the sweeps and tuning draw around.
_NOT_CLASSICAL = ("the observer and controller assume the classical Bouc-Wen plant (SPEC §2-3)"
                  ": use a 'force' or 'displacement' fit, or set = 1..4")  # fmt: skip


def _plant(section: str, table: dict, dtype, default, base=None, h0: float = 0.0):
    """The plant of ``[section]`` (``set``, the nine values, or ``fit``; ``default``: the
    values that a table without ``set``/``fit`` overrides) and the record of its fit file
    (``None`` without ``fit``)."""
    check_keys(section, table, ("set", "source", "fit", *PHYSICAL_NAMES))
    if "fit" in table:
        return _fitted_plant(section, table, dtype, base, h0)
    if default is not None and not is_classical(default) and "set" not in table:
        missing = [n for n in PHYSICAL_NAMES if n not in table]
        if missing:
            raise ConfigError(
                f"[{section}] without 'set' or 'fit' overrides the plant's values, but the "
                f"plant is a {type(default).__name__} from its fit and {_NOT_CLASSICAL} (or "
                f"give all of {', '.join(PHYSICAL_NAMES)})"
            )
    return _table_plant(section, table, dtype, default), None


def _table_plant(section: str, table: dict, dtype, default: PlantParams | None) -> PlantParams:
    if "set" in table:
        source = table.get("source", "table")
        if table["set"] not in (1, 2, 3, 4) or isinstance(table["set"], bool):
            raise ConfigError(f"'{section}.set' must be 1, 2, 3 or 4, got {table['set']!r}")
        if source not in ("table", "file"):
            raise ConfigError(f"'{section}.source' must be 'table' or 'file', got {source!r}")
        values = parameter_set(table["set"], source).as_dict()
    elif "source" in table:
        raise ConfigError(f"'{section}.source' needs '{section}.set'")
    elif default is not None and is_classical(default):
        values = default.as_dict()
    else:
        missing = [n for n in PHYSICAL_NAMES if n not in table]
        if missing:
            raise ConfigError(
                f"missing key '{section}.{missing[0]}': give all of {', '.join(PHYSICAL_NAMES)} "
                f"or 'set = 1..4'"
            )
        values = {}
    for n in PHYSICAL_NAMES:
        if n in table:
            values[n] = number(section, n, table[n])
    P = PlantParams.create(dtype=dtype, **values)
    try:
        check_plant(P, section)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    return P


def _signal(section: str, table: dict, kinds, dtype):
    if "kind" not in table:
        raise ConfigError(f"missing key '{section}.kind' (one of {', '.join(kinds)})")
    kind = table["kind"]
    if kind not in kinds:
        raise ConfigError(f"'{section}.kind' must be one of {', '.join(kinds)}, got {kind!r}")
    cls, required, optional = SIGNALS[kind]
    check_keys(section, table, ("kind", *required, *optional))
    for k in required:
        if k not in table:
            raise ConfigError(f"missing key '{section}.{k}' for kind = '{kind}'")
    args = dict(optional, **{k: v for k, v in table.items() if k != "kind"})
    for k, v in args.items():
        if isinstance(v, list):
            for x in v:
                number(section, k, x)
        elif v is not None:
            number(section, k, v)
    try:
        return cls.create(**args, dtype=dtype)
    except ValueError as err:
        raise ConfigError(f"[{section}]: {err}") from None


def parse_config(raw: dict, base: pathlib.Path | None = None) -> Config:
    """Validate a TOML mapping and build the loop's pytrees (see the module docstring);
    ``base`` is the folder that relative ``fit`` paths start from (the configuration file's;
    ``None``: the current directory)."""
    for s, table in raw.items():
        if s not in SECTIONS:
            raise ConfigError(f"unknown section [{s}]; allowed sections: {', '.join(SECTIONS)}")
        if not isinstance(table, dict):
            raise ConfigError(f"'{s}' must be a table (a [{s}] section), got {table!r}")
    for s in ("plant", "reference", "disturbance"):
        if s not in raw:
            raise ConfigError(f"missing section [{s}]")
    sim = dict(raw.get("simulation", {}))
    check_keys("simulation", sim, tuple(_SIM_KEYS))
    sim = dict(_SIM_KEYS, **sim)
    if sim["dtype"] not in ("float32", "float64"):
        raise ConfigError(
            f"'simulation.dtype' must be 'float32' or 'float64', got {sim['dtype']!r}"
        )
    if sim["dtype"] == "float64" and not jax.config.jax_enable_x64:
        raise ConfigError(
            "'simulation.dtype' is float64 but JAX runs in float32: call "
            "jax.config.update('jax_enable_x64', True) first (the CLI does), or set dtype = 'float32'"
        )
    dtype = jnp.dtype(sim["dtype"])
    for k, allowed in (("mode", MODES), ("method", tuple(TABLEAUX))):
        if not isinstance(sim[k], str) or sim[k] not in allowed:
            raise ConfigError(
                f"'simulation.{k}' must be one of {', '.join(allowed)}, got {sim[k]!r}"
            )
    for k in ("t_end", "dt", "clip"):
        number("simulation", k, sim[k], positive=True)
    if sim["Ts"] is not None:
        number("simulation", "Ts", sim["Ts"], positive=True)
    for k in ("checkpoint", "remat_step"):
        if not isinstance(sim[k], bool):
            raise ConfigError(f"'simulation.{k}' must be true or false, got {sim[k]!r}")
    try:
        gradient = from_settings(
            checkpoint=sim["checkpoint"], remat_step=sim["remat_step"],
            forward_sensitivity_max=sim["forward_sensitivity_max"],
            forward_sensitivity_width=sim["forward_sensitivity_width"],
        )  # fmt: skip
        settings = SimSettings(
            t_end=float(sim["t_end"]), dt=float(sim["dt"]), mode=sim["mode"], method=sim["method"],
            Ts=None if sim["Ts"] is None else float(sim["Ts"]), clip=float(sim["clip"]),
            measurement=sim["measurement"],
        )  # fmt: skip
    except ValueError as err:
        raise ConfigError(str(err)) from None

    # the initial hysteresis sets a fitted drive plant's internal states (identify.plant)
    ini_t = raw.get("initial", {})
    h0 = number("initial", "h", ini_t.get("h", _INITIAL_KEYS["h"]))
    plant, fit_p = _plant("plant", raw["plant"], dtype, None, base, h0)
    model, fit_m = (_plant("model", raw["model"], dtype, plant, base, h0) if "model" in raw
                    else (plant, None))  # fmt: skip
    if not is_classical(model):
        kind = f"a {type(model).__name__} ('{(fit_m or fit_p)['model']}' fit)"
        if fit_m:
            raise ConfigError(f"'model.fit' gives {kind}, but {_NOT_CLASSICAL}")
        raise ConfigError(f"[plant] fit gives {kind} and, without a [model] section, the model "
                          "is the plant; but the observer and controller assume the classical "
                          "Bouc-Wen plant (SPEC §2-3): add a [model] section with set = 1..4, the "
                          "nine values, or fit = a 'force' or 'displacement' fit")  # fmt: skip
    fits = {k: v for k, v in (("plant", fit_p), ("model", fit_m)) if v is not None}

    obs = dict(raw.get("observer", {}))
    check_keys("observer", obs, ("theta", "l_o", "k_o", "K3"))
    if "k_o" in obs and "K3" in obs:
        raise ConfigError("give either 'observer.k_o' or 'observer.K3', not both")
    theta = number("observer", "theta", obs.get("theta", 8.8), positive=True)
    l_o = number("observer", "l_o", obs.get("l_o", 10.2), positive=True)
    K3 = number("observer", "K3", obs.get("K3", 200.0), positive=True)
    k_o = number("observer", "k_o", obs["k_o"]) if "k_o" in obs else k_o_for_K3(theta, l_o, K3)
    observer = ObserverGains.create(theta, l_o, k_o, dtype=dtype)
    try:
        check_observer(observer)
    except ValueError as err:
        raise ConfigError(str(err)) from None

    ctl = dict(raw.get("controller", {}))
    check_keys("controller", ctl, ("kind", "feedback", *GAIN_NAMES))
    kind = ctl.pop("kind", "blf")
    if kind not in CONTROLLER_KINDS:
        raise ConfigError(
            f"'controller.kind' must be one of {', '.join(CONTROLLER_KINDS)}, got {kind!r}"
        )
    feedback = ctl.pop("feedback", "measured")
    if feedback not in FEEDBACKS:
        raise ConfigError(
            f"'controller.feedback' must be one of {', '.join(FEEDBACKS)}, got {feedback!r}"
        )
    # the domain of every gain (check_controller's), worded as every other number check: l, L1,
    # L2 > 0 (a barrier and saturation levels), the others >= 0
    gains = {k: number("controller", k, v, positive=k in ("l", "L1", "L2"), nonnegative=True)
             for k, v in ctl.items()}  # fmt: skip
    controller = ControllerGains.create(kind, feedback, dtype=dtype, **gains)
    try:
        check_controller(controller)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    if settings.measurement == "held":  # firmware reads the measurement only (SPEC §5)
        try:
            check_digital(kind, settings)
        except ValueError as err:
            raise ConfigError(f"'simulation.measurement' = 'held': {err}") from None

    reference = _signal("reference", raw["reference"], REFERENCE_KINDS, dtype)
    disturbance = _signal("disturbance", raw["disturbance"], DISTURBANCE_KINDS, dtype)

    ini = dict(raw.get("initial", {}))
    check_keys("initial", ini, tuple(_INITIAL_KEYS))
    ini = dict(_INITIAL_KEYS, **ini)
    if not isinstance(ini["allow_outside_barrier"], bool):
        raise ConfigError(
            "'initial.allow_outside_barrier' must be true or false, "
            f"got {ini['allow_outside_barrier']!r}"
        )
    for k in ("f", "h", "f_hat", "h_hat", "delta_hat"):
        number("initial", k, ini[k])
    scenario = Scenario.create(reference, disturbance, ini["f"], ini["h"], ini["f_hat"],
                               ini["h_hat"], ini["delta_hat"], dtype=dtype)  # fmt: skip
    if kind.startswith("blf") and not ini["allow_outside_barrier"]:
        f_seen = ini["f_hat"] if feedback == "estimate" else ini["f"]
        e0 = f_seen - float(_value_at_zero(reference))
        l = float(controller.l)
        if not abs(e0) < l:
            raise ConfigError(
                f"e(0) = {e0:.6g} is outside (-l, l) = (-{l}, {l}), where the barrier guarantee "
                "does not hold (Assumption 4): change initial.f or controller.l, or set "
                "initial.allow_outside_barrier = true to run it anyway"
            )
    params = LoopParams(plant=plant, model=model, observer=observer, controller=controller)
    return Config(params=params, scenario=scenario, settings=settings, dtype=sim["dtype"], raw=raw,
                  gradient=gradient, fits=fits)  # fmt: skip


#: f^d(0): one small program per reference kind, not one per elementary operation (each eager
#: operation compiles its own)
_value_at_zero = jax.jit(lambda reference: reference.value(0.0))


def split_config(raw: dict, section: str, allowed, what: str,
                 base: pathlib.Path | None = None) -> tuple[Config, dict]:  # fmt: skip
    """A simulate configuration plus one extra section (``[sweep]``, ``[tune]``): the parsed
    ``Config`` of every other section (its true plant any plant ``[plant]`` gives, a fit's
    included) and the extra section's table, whose keys must be among ``allowed`` (``what``
    names the kind of config in the error); ``base`` as for ``parse_config``."""
    raw = dict(raw)
    if section not in raw:
        raise ConfigError(f"missing section [{section}] ({what} is a simulate config plus it)")
    table = dict(raw.pop(section))
    for k in table:
        if k not in allowed:
            raise ConfigError(f"unknown key '{section}.{k}'; allowed: {', '.join(allowed)}")
    return parse_config(raw, base), table


def load_config(path: str | pathlib.Path) -> Config:
    """Read and validate a TOML file (``ConfigError`` on anything wrong, naming the key);
    relative ``fit`` paths start from the file's folder."""
    return parse_config(read_toml(path), pathlib.Path(path).resolve().parent)
