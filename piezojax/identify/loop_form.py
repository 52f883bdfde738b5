r"""What every voltage-to-displacement model of the free-motion actuator shares: the ``Model``
fields of its input and output, the default specs and states of the loop-form Bouc-Wen models
(``displacement`` of ``models`` and its variants in ``hysteresis``), the first-order lag, and the
map from loop-form to classical parameters. Both ``models`` and ``hysteresis`` import this module
(and ``models`` imports ``hysteresis``, never the other way).

The loop form (SPEC §7, the law in ``piezojax.models.hysteresis.loop_form_rate``):
$\alpha_2 \rho' + \alpha_1 \rho = k u + q$, $q = A u - h$, with $k = d_p - A$ [µm/V],
$a = A B$, $g = |A|\,\Gamma$ [µm/V²] and $B$ [1/V]; $\alpha_1 = 1$ fixed (the equation's scale)
and unit coefficient of $h$ ($h$ in µm). The measured output is $\rho + \rho_{\rm off}$ (sensor
offset). Units: µm, V, s.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from piezojax.identify.model import ParamSpec

inf = math.inf

#: The ``displacement`` model's default specs: generic orders of magnitude (20 µm over 150 V);
#: shared by the Bouc-Wen variants of ``hysteresis``.
DISPLACEMENT_SPECS = (
    ParamSpec("alpha1", 1.0, 0.0, inf, fixed=True),
    ParamSpec("alpha2", 1e-3, 1e-6, 1.0),
    ParamSpec("k", 0.1, -inf, inf, scale=0.1),
    ParamSpec("a", 1e-4, 0.0, inf),
    ParamSpec("g", 0.0, -inf, inf, scale=1e-4),
    ParamSpec("B", 1e-3, -inf, inf, scale=1e-3),
    ParamSpec("offset", 0.0, -inf, inf, scale=1.0),
    ParamSpec("rho0", 0.0, -inf, inf, fixed=True, scale=1.0),
    ParamSpec("q0", 0.0, -inf, inf, fixed=True, scale=1.0),
)

#: The ``Model`` fields of every voltage [V] to displacement [µm] model (the measured actuator's
#: record, the input linear between samples).
DISPLACEMENT_IO = dict(input_name="voltage", output_name="displacement", input_unit="V",
                       output_unit="um", input_sampling="linear")  # fmt: skip

#: The states of the loop-form Bouc-Wen models: (ρ, q) from (ρ0, q0), output ρ + offset.
LOOP_FORM_STATES = dict(
    initial_names=("rho0", "q0"),
    state_names=("rho", "q"),
    initial_state=lambda p: (p["rho0"], p["q0"]),
    output=lambda p, x: x[0] + p["offset"],
)


def lag(p, rho, drive):
    r"""$\rho'$ of the first-order actuator $\alpha_2 \rho' + \alpha_1 \rho = $ ``drive`` [µm]."""
    return (drive - p["alpha1"] * rho) / p["alpha2"]


def scalar(x) -> float:
    """A parameter as a float: an initial state's first record's value, or the value itself."""
    return float(x[0]) if isinstance(x, (list, tuple)) else float(x)


def displacement_physical(p: Mapping[str, float], u0: float = 0.0) -> dict[str, float]:
    r"""The classical parameters of a ``displacement`` fit: $A = a/B$, $d_p = k + A$,
    $\Gamma = g/|A|$, $h(0) = A u_0 - q_0$ with $u_0$ the record's first input sample. At $B = 0$
    (the quadratic-hysteresis limit) $A$ and $d_p$ are infinite."""
    B = float(p["B"])
    A = float(p["a"]) / B if B != 0 else math.copysign(math.inf, float(p["a"]))
    q0 = scalar(p["q0"])
    return dict(alpha1=float(p["alpha1"]), alpha2=float(p["alpha2"]), d_p=float(p["k"]) + A,
                A=A, B=B, Gamma=float(p["g"]) / abs(A) if math.isfinite(A) else 0.0,
                h0=A * u0 - q0 if u0 else -q0)  # fmt: skip


def displacement_from_physical(
    *, alpha1=1.0, alpha2, d_p, A, B, Gamma, offset=0.0, rho0=0.0, h0=0.0
) -> dict[str, float]:
    """The ``displacement`` model's parameters from classical ones (inverse of
    ``displacement_physical``; the record is assumed to start at u = 0)."""
    return dict(alpha1=alpha1, alpha2=alpha2, k=d_p - A, a=A * B, g=abs(A) * Gamma, B=B,
                offset=offset, rho0=rho0, q0=-h0)  # fmt: skip


__all__ = [
    "DISPLACEMENT_IO", "DISPLACEMENT_SPECS", "LOOP_FORM_STATES", "displacement_from_physical",
    "displacement_physical", "lag", "scalar",
]  # fmt: skip
