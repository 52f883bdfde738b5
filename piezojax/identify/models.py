r"""The three models that ``piezojax.identify`` fits: ``force``, ``displacement``, ``oscillator``.

Each is a :class:`~piezojax.identify.model.Model`: a vector field $x' = F_\theta(x, u, u')$, an
output map, an initial state built from parameters, a parameter spec (defaults: initial guesses
and bounds), how the input is sampled between samples, and the gauge that makes the parameters
unique. The engine knows none of this; adding a model is writing one more such instance.

Gauges (SPEC §7). A Bouc-Wen state can be rescaled, $h \to c\,h$, together with $A \to cA$ and
every coefficient that multiplies $h$ divided by $c$, without changing the output; $B$ and
$\Gamma$ do not change, because $\Gamma u' |c h| = c\,\Gamma u' |h|$ for $c > 0$. Each model
below is written in a form where that freedom (and every other one) is already removed, and its
``gauge`` string says how:

- ``force`` (SPEC §1, the force model in contact): normalised hysteresis $\tilde h = a_5 h$
  [mN/s] and the physical relation $a_4/a_5 = c_{ob}/k_{ob} = a_2/a_3$, so that

  $f' = -a_1 f + a_2 u' + a_3 u - (a_2/a_3)\,\tilde h' - \tilde h + \delta$,
  $\tilde h' = \tilde A u' - B |u'| \tilde h - \Gamma u' |\tilde h|$,

  with $\tilde A = a_5 A$ [mN/(V·s)] and $B$, $\Gamma$ [1/V] those of the physical law (the
  rescaling by $a_5 > 0$ leaves them unchanged). The six model parameters
  $(a_1, a_2, a_3, \tilde A, B, \Gamma)$ are the identifiable combinations of the nine physical
  ones (three gauges); ``force_physical`` maps them back once three physical parameters are
  fixed (default $\alpha_1 = 1$, $c_{ob} = 1$ and $d_p$). The parameter that holds $\Gamma$
  keeps the name ``Gammahat`` that configurations and fit.json files use.
- ``displacement`` (free motion, $F = 0$): $\alpha_2 \rho' + \alpha_1 \rho = d_p u - h$ with
  $\alpha_1 = 1$ fixed (the equation's scale) and unit coefficient of $h$ (so $h$ is in µm),
  written in the *loop form* $q = A u - h$ (the part of $h$ not proportional to $u$):

  $\alpha_2 \rho' + \alpha_1 \rho = k u + q$,
  $q' = a |u'| u - B |u'| q + g\,u' \,|u - (B/a)\, q|$,

  with $k = d_p - A$ [µm/V] (the net gain), $a = A B$ and $g = |A|\,\Gamma$ [µm/V²] (loop width
  and loop curvature; $|A|$ because $\Gamma u'|A u - q| = \Gamma |A|\,u'|u - q/A|$) and $B$
  [1/V] (how fast the loop saturates and forgets its start). This is the classical model
  exactly ($A = a/B$, $d_p = k + a/B$, $\Gamma = g/|A|$, ``displacement_physical``), but it
  stays regular where the data put it: on the measured actuator $B |u|$ is small over the
  loop, and in $(d_p, A, B, \Gamma)$ the least-squares valley runs to $A, d_p \to \infty$,
  $B, \Gamma \to 0$ with $d_p - A$, $AB$, $A\Gamma$ held — a point at infinity there, the
  finite point $B = 0$ here (the quadratic-hysteresis limit $q' = a|u'|u + g u'|u|$). The
  measured output is $\rho + \rho_{\rm off}$ (sensor offset). The initial state is
  $(\rho_0, q_0)$, $q_0 = A u(0) - h(0)$: either $q_0 = 0$ after a zero-voltage lead-in (the
  offset absorbs $-h(0)$; fixed by default), or both fitted when the record starts mid-loop. The
  law is ``piezojax.models.hysteresis.loop_form_rate``; the specs, states and physical maps are
  shared with ``hysteresis`` through ``loop_form``.
- ``oscillator`` (the Noël–Schoukens benchmark): $m y'' + c y' + k y + z = u$,
  $z' = A y' - B |y'| z - \Gamma y' |z|$; unit coefficient of $z$ ($z$ in N), so
  $m, c, k, A, B, \Gamma$ are all identifiable (the benchmark's $\beta, \gamma, \delta$ are
  not, README of the data: $B = \beta\gamma$, $\Gamma = \beta\delta$).

Units follow SPEC (force model mN, V, s; displacement µm, V, s) and SI for the benchmark.
"""

from __future__ import annotations

import math

from piezojax.identify.hysteresis import HYSTERESIS_MODELS
from piezojax.identify.loop_form import (
    DISPLACEMENT_IO,
    DISPLACEMENT_SPECS,
    LOOP_FORM_STATES,
    displacement_from_physical,
    displacement_physical,
    lag,
)
from piezojax.identify.model import Model, ParamSpec
from piezojax.models.bouc_wen import bouc_wen_rate
from piezojax.models.hysteresis import loop_form_rate

inf = math.inf


def _force_field(p, x, w):
    f, hn = x
    u, du = w
    hn_rate = bouc_wen_rate(hn, du, p["Ahat"], p["B"], p["Gammahat"])
    f_rate = -p["a1"] * f + p["a2"] * du + p["a3"] * u - (p["a2"] / p["a3"]) * hn_rate
    return (f_rate - hn + p["delta"], hn_rate)


FORCE = Model(
    name="force",
    param_names=("a1", "a2", "a3", "Ahat", "B", "Gammahat", "delta", "f0", "h0"),
    initial_names=("f0", "h0"),
    state_names=("f", "h_tilde"),
    vector_field=_force_field,
    initial_state=lambda p: (p["f0"], p["h0"]),
    output=lambda p, x: x[0],
    input_name="voltage",
    output_name="force",
    input_unit="V",
    output_unit="mN",
    input_sampling="linear",
    defaults=(
        ParamSpec("a1", 1.0, 0.0, inf),
        ParamSpec("a2", 1.0, 0.0, inf),
        ParamSpec("a3", 0.3, 0.0, inf),
        ParamSpec("Ahat", 0.1, 0.0, inf),
        ParamSpec("B", 0.05, -inf, inf),
        ParamSpec("Gammahat", 0.0, -inf, inf, scale=0.05),
        ParamSpec("delta", 0.0, -inf, inf, fixed=True, scale=1.0),
        ParamSpec("f0", 0.0, -inf, inf, scale=1.0),
        ParamSpec("h0", 0.0, -inf, inf, scale=1.0),
    ),
    gauge=(
        "normalised hysteresis h_tilde = a5*h [mN/s] with a4/a5 = a2/a3 (physical relation "
        "c_ob/k_ob); fitted Ahat = a5*A, B, Gammahat = Gamma (B and Gamma are unchanged by the "
        "rescaling of h), h0 = a5*h(0); the nine physical parameters have three gauges, fixed "
        "by alpha1, c_ob, d_p in force_physical()"
    ),
)


def force_physical(
    p: dict[str, float], *, alpha1: float = 1.0, c_ob: float = 1.0, d_p: float = 1.0773
) -> dict[str, float]:
    r"""The nine physical parameters of SPEC §1 from a ``force`` fit, with the three gauges fixed
    by the given $\alpha_1$, $c_{ob}$ and $d_p$ (defaults: Table I's $\alpha_1 = c_{ob} = 1$,
    set 1's $d_p$; a separate free-motion fit gives $d_p$ on a real actuator).

    $a_4 = a_2/d_p$, $a_5 = a_3/d_p$, $e_2 = c_{ob}/a_4$, $k_{ob} = a_5 e_2$,
    $p = (a_1 e_2 - \alpha_1)/k_{ob}$, $\alpha_2 = e_2 - p\,c_{ob}$, $A = \tilde A/a_5$,
    $\Gamma = \tilde\Gamma$ (gauge-invariant: $h \to c h$ leaves $B$ and $\Gamma$ unchanged),
    $h(0) = \tilde h(0)/a_5$.
    """
    a4 = p["a2"] / d_p
    a5 = p["a3"] / d_p
    e2 = c_ob / a4
    k_ob = a5 * e2
    pp = (p["a1"] * e2 - alpha1) / k_ob
    out = dict(
        alpha1=alpha1, alpha2=e2 - pp * c_ob, d_p=d_p, p=pp, c_ob=c_ob, k_ob=k_ob,
        A=p["Ahat"] / a5, B=p["B"], Gamma=p["Gammahat"], a4=a4, a5=a5,
    )  # fmt: skip
    if "h0" in p:
        h0 = p["h0"]
        out["h0"] = (h0[0] if isinstance(h0, (list, tuple)) else h0) / a5
    return out


def force_combinations(c) -> dict[str, float]:
    """The ``force`` model's parameters from the force coefficients ``c``
    (:class:`~piezojax.models.params.ForceCoefficients`): what a fit should recover. ``Gammahat`` is
    Gamma itself (module docstring); ``h0`` of the model is $a_5 h(0)$."""
    return dict(
        a1=float(c.a1), a2=float(c.a2), a3=float(c.a3), Ahat=float(c.a5 * c.A), B=float(c.B),
        Gammahat=float(c.Gamma),
    )  # fmt: skip


def _displacement_field(p, x, w):
    rho, q = x
    u, du = w
    return (lag(p, rho, p["k"] * u + q), loop_form_rate(q, u, du, p["a"], p["g"], p["B"]))


DISPLACEMENT = Model(
    name="displacement",
    param_names=tuple(s.name for s in DISPLACEMENT_SPECS),
    vector_field=_displacement_field,
    **LOOP_FORM_STATES,
    **DISPLACEMENT_IO,
    defaults=DISPLACEMENT_SPECS,
    gauge=(
        "alpha1 = 1 (scale of the actuator equation) and unit coefficient of h (h in um), in "
        "the loop form q = A u - h: k = d_p - A, a = A B, g = |A| Gamma, B (regular at the "
        "quadratic-hysteresis limit B -> 0 where A, d_p -> inf); physical_params has d_p, A, "
        "B, Gamma. q0 = -h(0) at u(0) = 0: 0 after a zero-voltage lead-in, or fitted"
    ),
    physical=displacement_physical,
)


def _oscillator_field(p, x, w):
    y, yd, z = x
    u, _ = w
    z_rate = bouc_wen_rate(z, yd, p["A"], p["B"], p["Gamma"])
    return (yd, (u - p["c"] * yd - p["k"] * y - z) / p["m"], z_rate)


OSCILLATOR = Model(
    name="oscillator",
    param_names=("m", "c", "k", "A", "B", "Gamma", "y0", "yd0", "z0"),
    initial_names=("y0", "yd0", "z0"),
    state_names=("y", "y_dot", "z"),
    vector_field=_oscillator_field,
    initial_state=lambda p: (p["y0"], p["yd0"], p["z0"]),
    output=lambda p, x: x[0],
    input_name="force",
    output_name="displacement",
    input_unit="N",
    output_unit="m",
    input_sampling="fourier",
    defaults=(
        ParamSpec("m", 1.0, 0.0, inf),
        ParamSpec("c", 1.0, 0.0, inf),
        ParamSpec("k", 1e4, 0.0, inf),
        ParamSpec("A", 1e4, 0.0, inf),
        ParamSpec("B", 1e3, -inf, inf),
        ParamSpec("Gamma", -1e3, -inf, inf),
        ParamSpec("y0", 0.0, -inf, inf, scale=1e-4),
        ParamSpec("yd0", 0.0, -inf, inf, scale=1e-2),
        ParamSpec("z0", 0.0, -inf, inf, scale=1.0),
    ),
    gauge="unit coefficient of z in the force balance (z in N): m, c, k, A, B, Gamma all unique",
)

#: The models by name (what ``[model] name`` in a fit config selects): the three above, then
#: the models beyond classical Bouc-Wen of ``hysteresis``.
MODELS: dict[str, Model] = {m.name: m for m in (FORCE, DISPLACEMENT, OSCILLATOR)}
MODELS.update(HYSTERESIS_MODELS)


def get_model(name: str) -> Model:
    """The model called ``name`` (one of ``MODELS``)."""
    if name not in MODELS:
        raise ValueError(f"model must be one of {sorted(MODELS)}, got {name!r}")
    return MODELS[name]


__all__ = ["DISPLACEMENT", "FORCE", "MODELS", "OSCILLATOR", "displacement_from_physical",
           "displacement_physical", "force_combinations", "force_physical", "get_model"]  # fmt: skip
