r"""A fit is a plant: the model of a ``piezojax fit`` result (``fit.json``) as the closed loop's
plant pytree (SPEC §1, §7).

**Force fits** (model ``force``) determine six combinations of the nine physical parameters,
$(a_1, a_2, a_3, \tilde A = a_5 A, B, \Gamma)$ (SPEC §7). Three gauges make the rest unique:
$\alpha_1$ and $c_{ob}$ (default 1, Table I) and $d_p$ (required: nothing in force data fixes
it). With them (``identify.models.force_physical``) $a_4 = a_2/d_p$, $a_5 = a_3/d_p$,
$e_2 = c_{ob}/a_4$, $k_{ob} = a_5 e_2$, $p = (a_1 e_2 - \alpha_1)/k_{ob}$,
$\alpha_2 = e_2 - p\,c_{ob}$, $A = \tilde A/a_5$; $B$ and $\Gamma$ are gauge-invariant. The
plant's ``params.force_coefficients`` reproduce the six combinations (to rounding) whatever the
gauges; the gauges only fix the units of $h$: the fit's state is $\tilde h = a_5 h$.

**Displacement fits** (free motion, $F = 0$: ``displacement``, ``displacement_gbw``,
``displacement_asym``, ``displacement_creep``, ``displacement_2pole``, ``prandtl_ishlinskii``)
give the actuator's drive $Y(u)$ [µm] and its lag, with $\alpha_1$ and $h$'s unit fixed by the
fit's gauge; the object ($c_{ob}$, $k_{ob}$) and the compliance $p$ (the actuator's
displacement per unit contact force, in that gauge) cannot come from a record without contact
force and are required. The plant is the actuator in contact, $\tau \rho' + \alpha_1 \rho =
Y - pF$, $c_{ob}\rho' + k_{ob}\rho = F$, and its free motion ($F = 0$) is the fitted model
exactly:

- ``displacement``: the classical ``PlantParams`` with $A = a/B$, $d_p = k + A$,
  $\Gamma = g/|A|$ (the loop form $q = A u - h$, ``identify.loop_form``);
- ``displacement_gbw``, ``displacement_asym``: ``GeneralizedPlantParams`` with the exponent
  $n$ and $B_n$, $\Gamma_n$ of ``identify.hysteresis.gbw_physical``, or the quadratic term
  $d_2 = k_2$;
- ``displacement_creep``: ``drive_plants.CreepPlantParams``. The fit adds the creep $c$ to the
  output after the lag ($y = \rho + c$), the plant puts it in the drive before the lag (so that
  the object acts on the whole displacement); the drive that gives the same free motion is
  $Y = (k + \alpha_2 k_c/\tau_c)\,u + q + \beta c$ with $\beta = \alpha_1 - \alpha_2/\tau_c$,
  i.e. the plant's $k$, $k_c$ and creep state are $k + \alpha_2 k_c/\tau_c$, $\beta k_c$ and
  $\beta c$;
- ``displacement_2pole``: ``drive_plants.TwoPolePlantParams`` (its first pole has unit gain:
  the fit's $\alpha_2$, $k$, $a$, $g$ divided by its $\alpha_1$, the plant's $\alpha_1 = 1$ on
  the output pole $\tau_2$);
- ``prandtl_ishlinskii``: ``drive_plants.PIPlantParams`` with the fit's weights on the
  thresholds $r_i = i\,r_{\max}/N$ and its smoothing $\epsilon$.

The loop starts at $u = 0$, so the fit's own initial state (that of its record) is not the
plant's: the plant's hysteresis state at $t = 0$ is the configuration's ``[initial] h``, in the
plant's units (µm for displacement fits; for force fits $h = \tilde h/a_5$, so
$h = d_p \tilde h(0)/a_3$ starts where the fit's record started). For the Bouc-Wen drive plants
$q(0) = -h(0)$ (with the creep at rest and the second pole in equilibrium); the plays of a
Prandtl–Ishlinskii plant start virgin ($z = 0$), and there a nonzero $h(0)$ is a constant offset
of the drive.

Models without a voltage input or without the actuator equation (``oscillator``,
``sparse_regression``) cannot be plants. Errors are ``FitPlantError`` (a ``ValueError``) with one
line naming the file or the model. Units: µm, V, s, mN.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import pathlib
from collections.abc import Mapping
from typing import Any

from piezojax.identify.hysteresis import asym_physical, gbw_physical
from piezojax.identify.loop_form import displacement_physical
from piezojax.identify.models import MODELS, force_physical
from piezojax.models.drive_plants import CreepPlantParams, PIPlantParams, TwoPolePlantParams
from piezojax.models.params import GeneralizedPlantParams, PlantParams


class FitPlantError(ValueError):
    """A fit file that cannot be read as a fit, or a fit that cannot be a plant."""


#: The model of force fits.
FORCE_MODEL = "force"
#: The free-motion displacement models that a plant can host, and the plant each becomes.
DISPLACEMENT_MODELS = {
    "displacement": "PlantParams",
    "displacement_gbw": "GeneralizedPlantParams",
    "displacement_asym": "GeneralizedPlantParams",
    "displacement_creep": "CreepPlantParams",
    "displacement_2pole": "TwoPolePlantParams",
    "prandtl_ishlinskii": "PIPlantParams",
}
#: Why the other fitted models cannot be plants.
NOT_PLANTS = {
    "oscillator": "the Bouc-Wen benchmark oscillator has a force input [N], not a voltage: it "
    "is no piezo actuator",
    "sparse_regression": "its equation rho' = c0 + c1 rho + c2 u + c3 u' + c4 rho|rho| has no "
    "drive Y(u) behind a linear lag, where the object's force could act",
}
#: The keys that a fit file must hold.
FIT_KEYS = ("model", "params", "converged")


@dataclasses.dataclass(frozen=True)
class GaugeKey:
    """A value that a plant needs beside its fit: the key's ``name`` (one of ``PHYSICAL_NAMES``),
    its ``default`` (``None``: required), its unit, whether it may be 0 (``zero_ok``) and ``why``
    the fit cannot give it (the error for a missing key says it)."""

    name: str
    default: float | None
    unit: str
    why: str
    zero_ok: bool = False


#: The gauges of a force fit (SPEC §7).
FORCE_KEYS = (
    GaugeKey("alpha1", 1.0, "-", "the scale of the actuator equation, one of the three gauges "
             "of a force fit (SPEC §7)"),
    GaugeKey("c_ob", 1.0, "mN*s/um", "the object's damping, one of the three gauges of a force "
             "fit (SPEC §7)"),
    GaugeKey("d_p", None, "um/V", "a force fit determines six combinations of the nine "
             "physical parameters (SPEC §7) and d_p, the actuator's voltage gain, fixes the "
             "scale of h: give it, e.g. from a free-motion displacement fit of the actuator"),
)  # fmt: skip
#: The object and the compliance of a displacement fit (the record has no contact force).
DISPLACEMENT_KEYS = (
    GaugeKey("p", None, "um/mN", "the actuator's compliance under the contact force: a "
             "free-motion displacement fit has no force in it (Table I set 1: 1.3)",
             zero_ok=True),
    GaugeKey("c_ob", None, "mN*s/um", "the object's damping: a free-motion displacement fit "
             "has no object in it (Table I: 1)"),
    GaugeKey("k_ob", None, "mN/um", "the object's stiffness: a free-motion displacement fit "
             "has no object in it (Table I set 1: 1/3.738)"),
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class FitFile:
    """A fit read from its ``fit.json``: the resolved ``path``, the ``sha256`` of its bytes, the
    ``model`` name and ``params`` (every parameter as a float: an initial state's first
    record's value)."""

    path: pathlib.Path
    sha256: str
    model: str
    params: dict[str, float]


def _scalar(name: str, x, where: str) -> float:
    if isinstance(x, list) and x:
        x = x[0]
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        raise FitPlantError(f"{where}: params.{name} must be a finite number, got {x!r}")
    return float(x)


def read_fit(path: str | pathlib.Path) -> FitFile:
    """Read the ``fit.json`` that ``piezojax fit`` wrote (``FitPlantError`` naming the file if
    it is missing, not JSON, lacks the keys of a fit, names a model piezojax does not know or
    lacks its parameters, or did not converge)."""
    path = pathlib.Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise FitPlantError(f"fit file not found: {path}") from None
    except OSError as err:
        raise FitPlantError(f"{path}: cannot be read ({err.strerror or err})") from None
    try:
        summary = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise FitPlantError(f"{path}: not a fit.json (not valid JSON: {err})") from None
    what = "not a fit.json written by `piezojax fit`"
    if not isinstance(summary, dict):
        raise FitPlantError(f"{path}: {what} (a JSON {type(summary).__name__}, not an object)")
    missing = [k for k in FIT_KEYS if k not in summary]
    if missing:
        raise FitPlantError(f"{path}: {what} (no {', '.join(repr(k) for k in missing)} key)")
    name, params = summary["model"], summary["params"]
    if not isinstance(params, dict):
        raise FitPlantError(f"{path}: {what} ('params' is not an object)")
    if not isinstance(name, str) or name not in MODELS:
        raise FitPlantError(f"{path}: model {name!r} is not a model piezojax fits (one of "
                            f"{', '.join(sorted(MODELS))})")  # fmt: skip
    lack = [n for n in MODELS[name].param_names if n not in params]
    if lack:
        raise FitPlantError(f"{path}: the '{name}' fit's params lack {', '.join(lack)}")
    if summary["converged"] is not True:
        why = summary.get("message", "")
        raise FitPlantError(f"{path}: the fit did not converge ({why}); refit it (more "
                            "iterations, other starts) before using it as a plant")  # fmt: skip
    values = {n: _scalar(n, params[n], str(path)) for n in MODELS[name].param_names}
    return FitFile(path.resolve(), hashlib.sha256(data).hexdigest(), name, values)


def plant_keys(model: str) -> tuple[GaugeKey, ...]:
    """The values beside the fit that a plant from a ``model`` fit needs (``FORCE_KEYS`` or
    ``DISPLACEMENT_KEYS``); ``FitPlantError`` naming the model if it cannot be a plant."""
    if model == FORCE_MODEL:
        return FORCE_KEYS
    if model in DISPLACEMENT_MODELS:
        return DISPLACEMENT_KEYS
    why = NOT_PLANTS.get(model, "piezojax knows no plant for it")
    hosts = ", ".join((FORCE_MODEL, *DISPLACEMENT_MODELS))
    raise FitPlantError(f"model '{model}' cannot be a plant: {why} (plants come from fits of "
                        f"{hosts})")  # fmt: skip


def force_plant(params: Mapping[str, float], *, alpha1: float = 1.0, c_ob: float = 1.0,
                d_p: float, dtype=None) -> PlantParams:  # fmt: skip
    """The classical plant of a ``force`` fit's ``params`` with the gauges $\\alpha_1$,
    $c_{ob}$, $d_p$ (module docstring; ``identify.models.force_physical``)."""
    ph = force_physical(dict(params), alpha1=alpha1, c_ob=c_ob, d_p=d_p)
    return PlantParams.create(dtype=dtype, **{k: ph[k] for k in PlantParams.__dataclass_fields__})


def _finite(model: str, values: Mapping[str, float]) -> None:
    bad = [k for k, v in values.items() if not math.isfinite(float(v))]
    if bad:
        raise FitPlantError(
            f"the '{model}' fit gives no finite {', '.join(bad)} (B = 0 is the "
            "quadratic-hysteresis limit, where A = a/B and d_p are infinite): refit it with B "
            "bounded away from 0"
        )


def displacement_plant(model: str, params: Mapping[str, float], *, p: float, c_ob: float,
                       k_ob: float, h0: float = 0.0, dtype=None):  # fmt: skip
    """The plant of a displacement-family fit of ``model`` with ``params`` in contact with the
    object (``c_ob`` [mN·s/µm], ``k_ob`` [mN/µm]) through the compliance ``p`` [µm/mN], its
    internal states set for the loop's initial hysteresis ``h0`` [µm] at u = 0 (module
    docstring)."""
    if model not in DISPLACEMENT_MODELS:
        plant_keys(model)  # raises: not a plant
        raise FitPlantError(f"a '{model}' fit is not a displacement fit")
    q = dict(params)
    obj = dict(p=p, c_ob=c_ob, k_ob=k_ob)
    if model == "prandtl_ishlinskii":
        N = sum(1 for k in q if k[:1] == "w" and k[1:].isdigit())
        return PIPlantParams.create(
            alpha1=q["alpha1"], alpha2=q["alpha2"], **obj, w0=q["w0"],
            weights=[q[f"w{i}"] for i in range(1, N)],
            thresholds=[i * q["r_max"] / N for i in range(1, N)], eps=q["eps"], dtype=dtype,
        )  # fmt: skip
    if model in ("displacement", "displacement_gbw", "displacement_asym"):
        ph = {"displacement": displacement_physical, "displacement_gbw": gbw_physical,
              "displacement_asym": asym_physical}[model](q)  # fmt: skip
        nine = dict(alpha1=ph["alpha1"], alpha2=ph["alpha2"], d_p=ph["d_p"], A=ph["A"],
                    B=ph["B"], Gamma=ph["Gamma"])  # fmt: skip
        _finite(model, nine)
        if model == "displacement":
            return PlantParams.create(dtype=dtype, **nine, **obj)
        return GeneralizedPlantParams.create(dtype=dtype, n=ph.get("n", 1.0),
                                             d2=ph.get("k2", 0.0), **nine, **obj)  # fmt: skip
    _finite(model, dict(A=q["a"] / q["B"] if q["B"] else math.inf))
    if model == "displacement_creep":
        beta = q["alpha1"] - q["alpha2"] / q["tau_c"]
        return CreepPlantParams.create(
            alpha1=q["alpha1"], alpha2=q["alpha2"], **obj,
            k=q["k"] + q["alpha2"] * q["kc"] / q["tau_c"], a=q["a"], g=q["g"], B=q["B"],
            kc=beta * q["kc"], tau_c=q["tau_c"], x0=[-h0, 0.0], dtype=dtype,
        )  # fmt: skip
    s = q["alpha1"]  # displacement_2pole: the first pole with unit gain
    return TwoPolePlantParams.create(
        alpha1=1.0, alpha2=q["alpha2"] / s, tau2=q["tau2"], **obj, k=q["k"] / s, a=q["a"] / s,
        g=q["g"] / s, B=q["B"], x0=[-h0, -h0], dtype=dtype,
    )  # fmt: skip


def plant_from_fit(fit: FitFile, values: Mapping[str, float], *, h0: float = 0.0, dtype=None):
    """The plant of ``fit`` with the keys of ``plant_keys(fit.model)`` taken from ``values``
    (defaults where it has none; ``FitPlantError`` naming a missing required key and why it is
    needed) and the loop's initial hysteresis ``h0`` (internal states of drive plants)."""
    keys = plant_keys(fit.model)
    kw = {}
    for g in keys:
        if g.name in values:
            kw[g.name] = float(values[g.name])
        elif g.default is not None:
            kw[g.name] = g.default
        else:
            raise FitPlantError(f"missing value '{g.name}' [{g.unit}]: {g.why}")
    if fit.model == FORCE_MODEL:
        return force_plant(fit.params, dtype=dtype, **kw)
    return displacement_plant(fit.model, fit.params, h0=h0, dtype=dtype, **kw)


def fit_record(fit: FitFile, values: Mapping[str, float]) -> dict[str, Any]:
    """What a run's outputs record of the fit it used: ``path`` (resolved), ``sha256``,
    ``model`` and the ``gauges`` (the values beside the fit, defaults included)."""
    gauges = {g.name: float(values.get(g.name, g.default)) for g in plant_keys(fit.model)
              if g.name in values or g.default is not None}  # fmt: skip
    return dict(path=str(fit.path), sha256=fit.sha256, model=fit.model, gauges=gauges)


def is_classical(plant) -> bool:
    """Whether ``plant`` is the classical ``PlantParams`` (what the observer and controller
    assume, and what sweeps and tuning draw around)."""
    return type(plant) is PlantParams


__all__ = [
    "DISPLACEMENT_KEYS", "DISPLACEMENT_MODELS", "FIT_KEYS", "FORCE_KEYS", "FORCE_MODEL",
    "NOT_PLANTS", "FitFile", "FitPlantError", "GaugeKey", "displacement_plant", "fit_record",
    "force_plant", "is_classical", "plant_from_fit", "plant_keys", "read_fit",
]  # fmt: skip
