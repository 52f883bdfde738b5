r"""Hysteresis models beyond classical Bouc-Wen for the free-motion piezo actuator.

Every model here is a :class:`~piezojax.identify.model.Model` for the generic output-error
engine, with the measured displacement $y = \rho + \rho_{\rm off}$ [µm] as output and the voltage
$u$ [V] as input (linear between samples), and is registered in
``piezojax.identify.models.MODELS`` so that ``[model] name = ...`` in a fit configuration
selects it. Units: µm, V, s. The laws are those of ``piezojax.models.hysteresis``; the pieces
shared with ``models.DISPLACEMENT`` are in ``loop_form``. The Bouc-Wen models share the *loop
form* of ``piezojax.identify.models.DISPLACEMENT`` (read its docstring first): $\alpha_1 = 1$
fixed (the scale of the actuator equation), unit coefficient of $h$ (so $h$ is in µm), and the
state $q = A u - h$ with $k = d_p - A$, $a$, $g$, $B$, which stays regular where the record
puts the classical model ($B|u| \ll 1$, the quadratic-hysteresis limit $A \to \infty$).

- ``displacement_gbw``: generalized Bouc-Wen with exponent $n$,
  $h' = A u' - B_n |u'|\,|h|^{n-1} h - \Gamma_n u' |h|^n$. In the loop form, with the
  normalised distance $s = (u - (B/a)\,q)/U$ [-] ($= h/(A U)$) and the fixed reference voltage
  $U = 100$ V (a conditioning constant, not a parameter):

  $\alpha_2 \rho' + \alpha_1 \rho = k u + q$,
  $q' = U\,(a\,|u'|\,s|s|^{n-1} + g\,u'\,|s|^n)$,

  $a = B_n |A|^{n-1} A\,U^{n-1}$, $g = \Gamma_n |A|^n U^{n-1}$ [µm/V²], $B = a/A$ [1/V]
  ($A^n U^{n-1}$ both, for the physical $A > 0$); at $n = 1$ this
  is ``displacement`` exactly. With $h$'s unit fixed by the output equation, $n$ adds no gauge.
  $|s|^{n-1}$ is ``piezojax.models.hysteresis.abs_power_m1`` (double where): value and gradient
  with respect to $n$ stay finite at $s = 0$ ($h = 0$).
- ``displacement_asym``: the classical loop plus a quadratic input term,
  $\alpha_2 \rho' + \alpha_1 \rho = k u + k_2 u^2 + q$ ($k_2$ [µm/V²]): the polynomial input
  function that the asymmetric Bouc-Wen models of piezoelectric stacks add (Zhu & Wang, Sens.
  Actuators A 181, 2012; Kang et al., "fractional-order normalized Bouc-Wen", 2020): the loop's
  two ends differ ($y(+u) \ne -y(-u)$) while the hysteresis law is unchanged.
- ``displacement_creep``: the classical model plus a slow first-order creep element in series,
  $c' = (k_c u - c)/\tau_c$, $y = \rho + c + \rho_{\rm off}$ ($k_c$ [µm/V], $\tau_c$ [s]).
- ``displacement_2pole``: the classical hysteresis behind a second-order linear actuator, two
  real poles in series: $\alpha_2 \rho_1' + \alpha_1 \rho_1 = k u + q$, $\tau_2 \rho' = \rho_1 -
  \rho$ ($\tau_2$ [s], bounded below by 0.2 ms, i.e. one sample, for the explicit RK4 step).
- ``prandtl_ishlinskii``: a weighted sum of $N = 12$ play operators on a fixed threshold grid
  $r_i = i\,r_{\max}/N$, $i = 0 \ldots N-1$, behind the same first-order lag:
  $\alpha_2 \rho' + \alpha_1 \rho = w_0 u + \sum_{i \ge 1} w_i z_i$, weights $w_i \ge 0$ [µm/V]
  fitted, $r_{\max} = 150$ V fixed (the amplitude: operators with $r \ge$ the half peak-to-peak
  never move). The play operator is the rate form
  $z_i' = \max(u', 0)\,S((u - z_i - r_i)/\epsilon) + \min(u', 0)\,S((z_i - u - r_i)/\epsilon)$
  with the logistic $S$ in place of the step function (smoothing $\epsilon$ [V], fixed, default
  0.5 V): an ODE the engine integrates at its stage times, differentiable in every parameter,
  which tends to the exact play operator as $\epsilon \to 0$: once an operator moves, it lags
  the exact one by about $\epsilon \ln(1 + \Delta u/\epsilon)$ ($\Delta u$ the input's travel
  since it started moving; $\approx 3$ V at 0.5 V and 150 V), a threshold shift that the fitted
  weights partly absorb (``piezojax.models.hysteresis.play_operator`` is the exact discrete
  recursion; the tests check the convergence). A larger $\epsilon$ (a few V) is a different,
  soft-cornered operator whose branches are smooth between the grid's thresholds;
  ``configs/fit_piezo_pi.toml`` takes $\epsilon = 3$ V, chosen by training error
  (docs/identification.md, result 5). The weights carry no gauge (the thresholds are fixed).
  Initial play states: the exact play recursion of the input history rest ($u = 0$, $z = 0$)
  $\to u_{\rm turn} \to u_{\rm start}$ (two monotone legs), with
  ``u_turn``, ``u_start`` fixed parameters read off the record: for the piezo record's window
  from $t = 3.5$ s, the step to $-87.1$ V and the rise to $118.2$ V. Default 0, 0: rest.
- ``sparse_regression``: the model that sparse regression found on this record (Chandra et al.,
  Appl. Phys. Lett. 2023): $\rho' = c_0 + c_1 \rho + c_2 u + c_3 u' + c_4 \rho|\rho|$, $y = \rho$
  ($c_0$ [µm/s] plays the sensor offset's part); refitted here by output error. It has no
  hysteresis state: its loop is the phase lag of a nonlinear first-order system.

The ``physical`` maps give the classical parameters ($d_p$, $A$, and the law's $B$, $\Gamma$) for
reports, without error bars.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import jax.numpy as jnp

from piezojax.identify.loop_form import (
    DISPLACEMENT_IO,
    DISPLACEMENT_SPECS,
    LOOP_FORM_STATES,
    displacement_physical,
    lag,
    scalar,
)
from piezojax.identify.model import Model, ParamSpec
from piezojax.models.hysteresis import (
    generalized_loop_form_rate,
    loop_form_rate,
    play_initial_state,
    play_rate,
)

inf = math.inf

#: Reference voltage of the generalized law's normalised distance s [V].
U_REF = 100.0
#: Play operators of the default Prandtl-Ishlinskii model.
PI_OPERATORS = 12


def _displacement_model(**fields) -> Model:
    """A ``Model`` from voltage [V] to displacement [µm], the input linear between samples (the
    measured actuator's record): every model of this module."""
    return Model(**DISPLACEMENT_IO, **fields)


def _classical_q_rate(p, q, u, du):
    return loop_form_rate(q, u, du, p["a"], p["g"], p["B"])


# Specs shared with ``models.DISPLACEMENT`` (generic orders of magnitude: 20 µm over 150 V).
_BW_SPECS = DISPLACEMENT_SPECS
_BW_NAMES = tuple(s.name for s in _BW_SPECS)
_BW_GAUGE = ("alpha1 = 1 and unit coefficient of h (h in um), loop form q = A u - h: k = d_p - A, "
             "a = A B, g = |A| Gamma, B (as model 'displacement')")  # fmt: skip


# --------------------------------------------------------------------------------------------
# Generalized Bouc-Wen (exponent n)


def _gbw_field(p, x, w):
    rho, q = x
    u, du = w
    q_rate = generalized_loop_form_rate(q, u, du, p["a"], p["g"], p["B"], p["n"], U_REF)
    return (lag(p, rho, p["k"] * u + q), q_rate)


def gbw_physical(p: Mapping[str, float], u0: float = 0.0) -> dict[str, float]:
    r"""Physical parameters of a ``displacement_gbw`` fit: $A = a/B$, $d_p = k + A$,
    $B_n = a/(|A|^{n-1} A\,U^{n-1})$, $\Gamma_n = g/(|A|^n U^{n-1})$ [µm$^{1-n}$/V], $n$,
    $h(0) = A u_0 - q_0$ (classical ``displacement_physical`` at $n = 1$).

    With $h = A U s$: $|h|^{n-1} h = |A|^{n-1} A\,U^n s|s|^{n-1}$ and
    $|h|^n = |A|^n U^n |s|^n$, so $a = B_n |A|^{n-1} A\,U^{n-1}$ and
    $g = \Gamma_n |A|^n U^{n-1}$, for either sign of $A$."""
    B, a, n = float(p["B"]), float(p["a"]), float(p["n"])
    A = a / B if B != 0 else math.copysign(math.inf, a)
    if math.isfinite(A):
        g_scale = abs(A) ** n * U_REF ** (n - 1)
        b_scale = g_scale / abs(A) * A
    else:
        g_scale = b_scale = math.inf
    return dict(alpha1=float(p["alpha1"]), alpha2=float(p["alpha2"]), d_p=float(p["k"]) + A,
                A=A, B=a / b_scale, Gamma=float(p["g"]) / g_scale, n=n,
                h0=A * u0 - scalar(p["q0"]) if u0 else -scalar(p["q0"]))  # fmt: skip


DISPLACEMENT_GBW = _displacement_model(
    name="displacement_gbw",
    param_names=(*_BW_NAMES, "n"),
    vector_field=_gbw_field,
    **LOOP_FORM_STATES,
    defaults=(*_BW_SPECS, ParamSpec("n", 1.0, 0.25, 4.0)),
    gauge=_BW_GAUGE + "; exponent n with s = (u - (B/a) q)/U, U = 100 V fixed: a = B_n |A|^(n-1) "
    "A U^(n-1), g = Gamma_n |A|^n U^(n-1), B = a/A (h in um fixes the scale: no gauge in n)",
    physical=gbw_physical,
)


# --------------------------------------------------------------------------------------------
# Asymmetric Bouc-Wen (quadratic input function)


def _asym_field(p, x, w):
    rho, q = x
    u, du = w
    drive = p["k"] * u + p["k2"] * u * u + q
    return (lag(p, rho, drive), _classical_q_rate(p, q, u, du))


def asym_physical(p: Mapping[str, float], u0: float = 0.0) -> dict[str, float]:
    """The classical parameters of a ``displacement_asym`` fit and its ``k2`` [µm/V²]."""
    return dict(displacement_physical(p, u0), k2=float(p["k2"]))


DISPLACEMENT_ASYM = _displacement_model(
    name="displacement_asym",
    param_names=(*_BW_NAMES, "k2"),
    vector_field=_asym_field,
    **LOOP_FORM_STATES,
    defaults=(*_BW_SPECS, ParamSpec("k2", 0.0, -inf, inf, scale=1e-5)),
    gauge=_BW_GAUGE + "; k2 [um/V^2] multiplies u^2 in the actuator equation (no gauge)",
    physical=asym_physical,
)


# --------------------------------------------------------------------------------------------
# Creep in series


def _creep_field(p, x, w):
    rho, q, c = x
    u, du = w
    return (lag(p, rho, p["k"] * u + q), _classical_q_rate(p, q, u, du),
            (p["kc"] * u - c) / p["tau_c"])  # fmt: skip


def creep_physical(p: Mapping[str, float], u0: float = 0.0) -> dict[str, float]:
    """The classical parameters of a ``displacement_creep`` fit and the creep element's."""
    return dict(displacement_physical(p, u0), kc=float(p["kc"]), tau_c=float(p["tau_c"]))


DISPLACEMENT_CREEP = _displacement_model(
    name="displacement_creep",
    param_names=(*_BW_NAMES, "kc", "tau_c", "c0"),
    initial_names=("rho0", "q0", "c0"),
    state_names=("rho", "q", "c"),
    vector_field=_creep_field,
    initial_state=lambda p: (p["rho0"], p["q0"], p["c0"]),
    output=lambda p, x: x[0] + x[2] + p["offset"],
    defaults=(
        *_BW_SPECS,
        ParamSpec("kc", 0.0, -inf, inf, scale=0.01),
        ParamSpec("tau_c", 1.0, 0.05, 100.0),
        ParamSpec("c0", 0.0, -inf, inf, fixed=True, scale=1.0),
    ),
    gauge=_BW_GAUGE + "; creep c' = (kc u - c)/tau_c added to the output (c0 its initial value; "
    "with rho0 and the offset the three levels are separated only by their dynamics)",
    physical=creep_physical,
)


# --------------------------------------------------------------------------------------------
# Second pole


def _two_pole_field(p, x, w):
    rho, rho1, q = x
    u, du = w
    return ((rho1 - rho) / p["tau2"], lag(p, rho1, p["k"] * u + q),
            _classical_q_rate(p, q, u, du))  # fmt: skip


def two_pole_physical(p: Mapping[str, float], u0: float = 0.0) -> dict[str, float]:
    """The classical parameters of a ``displacement_2pole`` fit and the second time constant."""
    return dict(displacement_physical(p, u0), tau2=float(p["tau2"]))


DISPLACEMENT_2POLE = _displacement_model(
    name="displacement_2pole",
    param_names=(*_BW_NAMES, "tau2", "rho10"),
    initial_names=("rho0", "rho10", "q0"),
    state_names=("rho", "rho1", "q"),
    vector_field=_two_pole_field,
    initial_state=lambda p: (p["rho0"], p["rho10"], p["q0"]),
    output=lambda p, x: x[0] + p["offset"],
    defaults=(
        *_BW_SPECS,
        ParamSpec("tau2", 1e-3, 2e-4, 1.0),
        ParamSpec("rho10", 0.0, -inf, inf, fixed=True, scale=1.0),
    ),
    gauge=_BW_GAUGE + "; second real pole tau2 [s] in series (on a single 1 Hz sine alpha2 and "
    "tau2 are nearly confounded: their sum sets the phase lag)",
    physical=two_pole_physical,
)


# --------------------------------------------------------------------------------------------
# Prandtl-Ishlinskii


def prandtl_ishlinskii_model(n_operators: int = PI_OPERATORS, name: str | None = None) -> Model:
    """A Prandtl-Ishlinskii model with ``n_operators`` (module docstring; operator 0 is the
    linear term $w_0 u$, the others are smoothed play operators $z_1 \\ldots z_{N-1}$)."""
    if n_operators < 2:
        raise ValueError(f"a Prandtl-Ishlinskii model needs >= 2 operators, got {n_operators}")
    N = int(n_operators)
    wn = tuple(f"w{i}" for i in range(N))
    zn = tuple(f"z{i}" for i in range(1, N))

    def thresholds(p):
        return [i * p["r_max"] / N for i in range(1, N)]

    def field(p, x, w):
        rho, zs = x[0], x[1:]
        u, du = w
        drive = p["w0"] * u + sum(p[f"w{i + 1}"] * z for i, z in enumerate(zs))
        rates = tuple(
            play_rate(z, u, du, r, p["eps"]) for z, r in zip(zs, thresholds(p), strict=True)
        )
        return (lag(p, rho, drive), *rates)

    def initial(p):
        zs = tuple(play_initial_state(r, p["u_turn"], p["u_start"]) for r in thresholds(p))
        return (p["rho0"], *zs)

    def physical(p, u0: float = 0.0):
        r = [0.0] + [i * float(p["r_max"]) / N for i in range(1, N)]
        return dict(alpha2=float(p["alpha2"]), thresholds_V=r,
                    weights_um_per_V=[float(p[n]) for n in wn],
                    static_gain_um_per_V=float(sum(float(p[n]) for n in wn)))  # fmt: skip

    return _displacement_model(
        name=name or "prandtl_ishlinskii",
        param_names=(
            "alpha1",
            "alpha2",
            *wn,
            "r_max",
            "eps",
            "u_turn",
            "u_start",
            "offset",
            "rho0",
        ),  # fmt: skip
        initial_names=("rho0",),
        state_names=("rho", *zn),
        vector_field=field,
        initial_state=initial,
        output=lambda p, x: x[0] + p["offset"],
        defaults=(
            ParamSpec("alpha1", 1.0, 0.0, inf, fixed=True),
            ParamSpec("alpha2", 1e-3, 1e-6, 1.0),
            ParamSpec("w0", 0.05, 0.0, inf),
            *(ParamSpec(n, 0.01, 0.0, inf) for n in wn[1:]),
            ParamSpec("r_max", 150.0, 0.0, inf, fixed=True),
            ParamSpec("eps", 0.5, 0.0, inf, fixed=True),
            ParamSpec("u_turn", 0.0, -inf, inf, fixed=True),
            ParamSpec("u_start", 0.0, -inf, inf, fixed=True),
            ParamSpec("offset", 0.0, -inf, inf, scale=1.0),
            ParamSpec("rho0", 0.0, -inf, inf, fixed=True, scale=1.0),
        ),
        gauge=f"alpha1 = 1; {N} operators, thresholds r_i = i r_max/{N} fixed (r_0 = 0: the "
        "linear term w0 u), weights w_i >= 0 [um/V] unique; play smoothing eps [V] fixed",
        physical=physical,
    )


PRANDTL_ISHLINSKII = prandtl_ishlinskii_model()


# --------------------------------------------------------------------------------------------
# The sparse-regression baseline


def _sparse_field(p, x, w):
    (rho,) = x
    u, du = w
    return (p["c0"] + p["c1"] * rho + p["c2"] * u + p["c3"] * du + p["c4"] * rho * jnp.abs(rho),)


SPARSE_REGRESSION = _displacement_model(
    name="sparse_regression",
    param_names=("c0", "c1", "c2", "c3", "c4", "rho0"),
    initial_names=("rho0",),
    state_names=("rho",),
    vector_field=_sparse_field,
    initial_state=lambda p: (p["rho0"],),
    output=lambda p, x: x[0],
    defaults=(
        ParamSpec("c0", 0.0, -inf, inf, scale=10.0),  # [um/s]
        ParamSpec("c1", -100.0, -inf, inf, scale=10.0),  # [1/s]
        ParamSpec("c2", 10.0, -inf, inf, scale=1.0),  # [um/(V s)]
        ParamSpec("c3", 0.0, -inf, inf, scale=0.01),  # [um/V]
        ParamSpec("c4", 0.0, -inf, inf, scale=0.1),  # [1/(um s)]
        ParamSpec("rho0", 0.0, -inf, inf, fixed=True, scale=1.0),
    ),
    gauge="none: the five coefficients of Chandra et al.'s form and rho0 are unique (c0 absorbs "
    "the sensor offset)",
)

#: The models of this module, by name (merged into ``models.MODELS``).
HYSTERESIS_MODELS: dict[str, Model] = {
    m.name: m
    for m in (
        DISPLACEMENT_GBW,
        DISPLACEMENT_ASYM,
        DISPLACEMENT_CREEP,
        DISPLACEMENT_2POLE,
        PRANDTL_ISHLINSKII,
        SPARSE_REGRESSION,
    )  # fmt: skip
}

__all__ = [
    "DISPLACEMENT_2POLE", "DISPLACEMENT_ASYM", "DISPLACEMENT_CREEP", "DISPLACEMENT_GBW",
    "HYSTERESIS_MODELS", "PI_OPERATORS", "PRANDTL_ISHLINSKII", "SPARSE_REGRESSION", "U_REF",
    "asym_physical", "creep_physical", "gbw_physical", "prandtl_ishlinskii_model",
    "two_pole_physical",
]  # fmt: skip
