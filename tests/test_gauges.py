"""Every map between a fitted model's parameters and physical ones, checked against the physical
model it maps to: the fitted model and the physical model, each integrated by its own equations
from the same initial state under the same voltage, give the same output to within the
integrators' error.

The voltage is linear between samples (what the models' ``linear`` input sampling assumes), so
both sides see the same input exactly; the physical side carries $u$ as a state with $u' = v$ as
the closed loop does (``closed_loop``: state $(f, h, u, \\ldots)$). The fitted models run on the
identification engine's RK4 (``predict``), the physical ones on the closed loop's default
Dormand-Prince 5 (``integrate.DOPRI5``), so that neither side is the other's discretisation.

Tolerance (``integration_tolerance``): with $y(h)$ a run at step $h$ and $y^*$ the exact
solution, $y(h) - y^* = [y(h) - y(h/2)] + [y(h/2) - y^*]$. Wherever the method converges at
least at first order, $|y(h/2) - y^*| \\le |y(h) - y^*|/2$, so $|y(h) - y^*| \\le 2\\,|y(h) -
y(h/2)|$ (any order, so the |h| and |u'| kinks that lower RK's order locally do not void it).
Both sides approximate the same $y^*$ when the map is right, so their difference is at most the
sum of the two bounds, plus float64 rounding accumulated over the steps (bounded by
``ROUNDING`` = 100 operations per step, each off by one ulp of the output's scale).
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from piezojax.identify.hysteresis import (
    DISPLACEMENT_ASYM,
    DISPLACEMENT_GBW,
    asym_physical,
    gbw_physical,
    prandtl_ishlinskii_model,
)
from piezojax.identify.models import (
    DISPLACEMENT,
    FORCE,
    displacement_from_physical,
    displacement_physical,
    force_combinations,
    force_physical,
)
from piezojax.identify.records import Record
from piezojax.identify.simulate import predict
from piezojax.models.bouc_wen import bouc_wen_rate
from piezojax.models.hysteresis import generalized_bouc_wen_rate, play_rate
from piezojax.models.params import PHYSICAL_NAMES, PlantParams, force_coefficients, parameter_set
from piezojax.models.plant import force_rate, hysteresis_rate
from piezojax.sim.integrate import DOPRI5, rk_step

#: Operations per integration step whose rounding ``integration_tolerance`` allows for.
ROUNDING = 100
EPS = float(np.finfo(np.float64).eps)

DT = 2e-3  # the sample step of the fit records (README result 1)
T = np.arange(0.0, 2.0, DT)


def voltage(t, amplitude=25.0, offset=0.0, seed=1):
    """A multisine (0.13-3.3 Hz, peaks about +-100 V at the default amplitude)."""
    rng = np.random.default_rng(seed)
    freqs = np.array([0.13, 0.31, 0.57, 0.93, 1.41, 2.17, 3.3])
    ph = rng.uniform(0, 2 * np.pi, freqs.size)
    return offset + amplitude * np.sin(2 * np.pi * freqs[:, None] * t[None] + ph[:, None]).sum(0)


@functools.partial(jax.jit, static_argnames=("rates", "substeps"))
def _open_loop(rates, params, x0, u, dt, substeps):
    v = jnp.diff(u) / dt  # the voltage is linear between samples: v constant on each interval
    h = dt / substeps

    def field(x, vv):
        *states, uu = x
        return (*rates(params, tuple(states), uu, vv), vv), None

    def sample(x, vv):
        w = jnp.full((DOPRI5.stages,), vv)
        x = lax.fori_loop(0, substeps, lambda _, x: rk_step(field, x, h, w, DOPRI5)[0], x)
        return x, x[:-1]

    x0 = tuple(jnp.asarray(a, dtype=u.dtype) for a in x0) + (u[0],)
    _, xs = lax.scan(sample, x0, v)
    return tuple(jnp.concatenate([x0[i][None], xs[i]]) for i in range(len(x0) - 1))


def open_loop(rates, params, x0, u, substeps):
    """The states of ``x' = rates(params, x, u, v)`` at the samples, the voltage ``u`` linear
    between samples, ``substeps`` Dormand-Prince 5 steps per sample (NumPy arrays)."""
    xs = _open_loop(rates, params, tuple(x0), jnp.asarray(u), DT, substeps)
    return [np.asarray(x) for x in xs]


def integration_tolerance(model_runs, plant_runs):
    """(max |model - plant|, its bound) from runs at steps h and h/2 of each (module docstring)."""
    (m1, m2), (p1, p2) = model_runs, plant_runs
    scale = max(np.abs(m2).max(), np.abs(p2).max())
    rounding = ROUNDING * 2 * m1.size * EPS * scale  # 2 substeps per sample on the finer runs
    tol = 2 * np.abs(m1 - m2).max() + 2 * np.abs(p1 - p2).max() + rounding
    return float(np.abs(m1 - p1).max()), float(tol)


def nrmse(a, b):
    return float(np.sqrt(np.mean((a - b) ** 2)) / np.std(b))


# --------------------------------------------------------------------------------------------
# The force model (SPEC §1, §7)


def _plant_rates(c, x, u, v):
    """SPEC §1 as the closed loop integrates it (plant.py), open loop, no disturbance."""
    f, h = x
    hd = hysteresis_rate(c, h, v)
    return force_rate(c, f, u, v, hd, h, 0.0), hd


def _force_check(c, p, f0, h0, u):
    rec = Record(T, u)
    model = [predict(FORCE, p, rec, substeps=s) for s in (1, 2)]
    plant = [open_loop(_plant_rates, c, (f0, h0), u, s)[0] for s in (1, 2)]
    err, tol = integration_tolerance(model, plant)
    return err, tol, nrmse(model[0], plant[0])


@pytest.mark.parametrize("number", [1, 2, 3, 4])
def test_force_model_at_the_combinations_is_the_plant(number):
    """``FORCE`` at ``force_combinations(c)``, f(0) and h~(0) = a5 h(0) set, reproduces the
    plant's force under the same voltage (Γ~ = Γ/a5 missed it by 0.16-3.7 % NRMSE)."""
    c = force_coefficients(parameter_set(number))
    f0, h0 = 0.5, 0.3
    p = dict(force_combinations(c), delta=0.0, f0=f0, h0=float(c.a5) * h0)
    err, tol, miss = _force_check(c, p, f0, h0, voltage(T))
    assert err <= tol, f"set {number}: max error {err:.3e} > {tol:.3e} (NRMSE {miss:.2e})"


# Three choices of the gauges (alpha1, c_ob, d_p) that force_physical fixes.
@pytest.mark.parametrize("gauges", [dict(), dict(alpha1=1.0, c_ob=1.0, d_p=0.9),
                                    dict(alpha1=2.0, c_ob=0.5, d_p=1.5)])  # fmt: skip
def test_force_physical_is_a_plant_with_the_models_force(gauges):
    """A ``force`` parameter set (not from ``force_combinations``), mapped by
    ``force_physical`` under any choice of the three gauges, is a plant (``PlantParams``) whose
    force is the model's, from h(0) = h~(0)/a5."""
    p = dict(a1=1.0, a2=0.9, a3=0.25, Ahat=0.05, B=0.03, Gammahat=0.012, delta=0.0, f0=0.3,
             h0=0.02)  # fmt: skip
    phys = force_physical(p, **gauges)
    P = PlantParams.create(**{n: phys[n] for n in PHYSICAL_NAMES})
    c = force_coefficients(P)
    assert float(c.a5) == pytest.approx(phys["a5"], rel=1e-14)
    err, tol, miss = _force_check(c, p, p["f0"], p["h0"] / phys["a5"], voltage(T))
    assert err <= tol, f"{gauges}: max error {err:.3e} > {tol:.3e} (NRMSE {miss:.2e})"


# --------------------------------------------------------------------------------------------
# Free-motion displacement models: the actuator equation of SPEC §1 with F = 0


def _actuator_rates(q, x, u, v):
    """alpha2 rho' + alpha1 rho = d_p u + d2 u^2 - h, h' the (generalized) Bouc-Wen law."""
    rho, h = x
    hd = generalized_bouc_wen_rate(h, v, q["A"], q["B"], q["Gamma"], q["n"])
    drive = q["d_p"] * u + q["d2"] * u * u - h
    return (drive - q["alpha1"] * rho) / q["alpha2"], hd


def _classical_rates(q, x, u, v):
    rho, h = x
    hd = bouc_wen_rate(h, v, q["A"], q["B"], q["Gamma"])
    return (q["d_p"] * u - h - q["alpha1"] * rho) / q["alpha2"], hd


def _displacement_check(model, p, phys, u, rates=_actuator_rates, extra=None):
    """The fitted ``model`` at ``p`` against the actuator with the physical ``phys`` (its
    ``h0``; rho(0) = p's rho0, output rho + offset)."""
    q = dict(n=1.0, d2=0.0)
    q.update(extra or {})
    q.update({k: float(phys[k]) for k in ("alpha1", "alpha2", "d_p", "A", "B", "Gamma")})
    rec = Record(T, u)
    fitted = [predict(model, p, rec, substeps=s) for s in (1, 2)]
    x0 = (p["rho0"], phys["h0"])
    plant = [open_loop(rates, q, x0, u, s)[0] + p["offset"] for s in (1, 2)]
    err, tol = integration_tolerance(fitted, plant)
    return err, tol, nrmse(fitted[0], plant[0])


# Loop-form parameters near the measured actuator's (README result 3), with B > 0 and, for the
# sign of the map, B < 0 (A = a/B < 0); the record starts mid-loop (u(0) != 0, q0 != 0).
LOOP = dict(alpha1=1.0, alpha2=9.7e-3, k=0.128, a=1.5e-4, g=4e-5, B=1.1e-3, offset=-0.1,
            rho0=1.5, q0=-0.33)  # fmt: skip


@pytest.mark.parametrize("B", [1.1e-3, -1.1e-3])
def test_displacement_physical_is_the_classical_actuator(B):
    """``displacement_physical`` of a loop-form set, with h(0) = A u(0) - q0, is the classical
    Bouc-Wen actuator with the loop form's output (for either sign of A = a/B: Γ = g/|A|)."""
    p = dict(LOOP, B=B)
    u = voltage(T, offset=20.0)
    phys = displacement_physical(dict(p, q0=[p["q0"]]), u0=float(u[0]))
    err, tol, miss = _displacement_check(DISPLACEMENT, p, phys, u, rates=_classical_rates)
    assert err <= tol, f"B = {B}: max error {err:.3e} > {tol:.3e} (NRMSE {miss:.2e})"


@pytest.mark.parametrize("A", [0.14, -0.14])
def test_displacement_from_physical_is_the_classical_actuator(A):
    """The inverse map: classical parameters (record from u = 0) to the loop form."""
    phys = dict(alpha1=1.0, alpha2=9.7e-3, d_p=0.27, A=A, B=math.copysign(1.1e-3, A),
                Gamma=3e-4, offset=-0.1, rho0=1.5, h0=0.4)  # fmt: skip
    p = displacement_from_physical(**phys)
    u = voltage(T)
    u = u - u[0]
    err, tol, miss = _displacement_check(DISPLACEMENT, p, phys, u, rates=_classical_rates)
    assert err <= tol, f"A = {A}: max error {err:.3e} > {tol:.3e} (NRMSE {miss:.2e})"


@pytest.mark.parametrize("B", [1.1e-3, -1.1e-3])
def test_gbw_physical_is_the_generalized_actuator(B):
    """``gbw_physical`` (n = 1.4) is the generalized law's actuator (``bouc_wen``'s
    $h' = A v - B_n |v||h|^{n-1} h - Γ_n v |h|^n$, as ``GeneralizedPlantParams`` uses it)."""
    p = dict(LOOP, B=B, n=1.4)
    u = voltage(T, offset=20.0)
    phys = gbw_physical(dict(p, q0=[p["q0"]]), u0=float(u[0]))
    assert all(isinstance(v, float) and math.isfinite(v) for v in phys.values()), phys
    err, tol, miss = _displacement_check(DISPLACEMENT_GBW, p, phys, u, extra=dict(n=1.4))
    assert err <= tol, f"B = {B}: max error {err:.3e} > {tol:.3e} (NRMSE {miss:.2e})"


def test_gbw_physical_at_n_1_is_displacement_physical():
    p = dict(LOOP, n=1.0, q0=[LOOP["q0"]])
    for B in (1.1e-3, -1.1e-3):
        a, b = gbw_physical(dict(p, B=B), u0=30.0), displacement_physical(dict(p, B=B), u0=30.0)
        for k, v in b.items():
            assert a[k] == pytest.approx(v, rel=1e-14), (B, k)


def test_asym_physical_is_the_actuator_with_a_quadratic_input():
    """``asym_physical``'s k2 is the generalized plant's d2 (d_p u + d2 u^2 - h)."""
    p = dict(LOOP, k2=-2e-4)
    u = voltage(T, offset=20.0)
    phys = asym_physical(dict(p, q0=[p["q0"]]), u0=float(u[0]))
    err, tol, miss = _displacement_check(DISPLACEMENT_ASYM, p, phys, u, extra=dict(d2=phys["k2"]))
    assert err <= tol, f"max error {err:.3e} > {tol:.3e} (NRMSE {miss:.2e})"


def _play_rates(q, x, u, v):
    rho, *z = x
    z = jnp.stack(z)
    zd = play_rate(z, u, v, q["thresholds"], q["eps"])
    drive = q["w0"] * u + jnp.sum(q["weights"] * z)
    return ((drive - rho) / q["alpha2"], *zd)


def test_prandtl_ishlinskii_physical_is_the_plant_of_its_plays():
    """The PI model's ``physical`` (thresholds, weights) drives ``drive_plants``' plays (the
    PI plant's equations) to the model's output: thresholds and weights pair up as fitted."""
    model = prandtl_ishlinskii_model(5)
    p = {s.name: s.value for s in model.defaults}
    p.update(alpha2=5e-3, w0=0.05, w1=0.02, w2=0.01, w3=0.005, w4=0.03, eps=2.0, offset=0.2,
             rho0=0.0)  # fmt: skip
    phys = model.physical(p)
    assert phys["thresholds_V"][0] == 0.0  # operator 0: the linear term
    q = dict(alpha2=phys["alpha2"], eps=p["eps"], w0=phys["weights_um_per_V"][0],
             weights=jnp.asarray(phys["weights_um_per_V"][1:]),
             thresholds=jnp.asarray(phys["thresholds_V"][1:]))  # fmt: skip
    assert phys["static_gain_um_per_V"] == pytest.approx(sum(phys["weights_um_per_V"]))
    u = voltage(T)
    u = u - u[0]  # from rest (u_turn = u_start = 0: every play at 0)
    rec = Record(T, u)
    fitted = [predict(model, p, rec, substeps=s) for s in (1, 2)]
    x0 = (0.0,) * 5
    plant = [open_loop(_play_rates, q, x0, u, s)[0] + p["offset"] for s in (1, 2)]
    err, tol = integration_tolerance(fitted, plant)
    assert err <= tol, f"max error {err:.3e} > {tol:.3e}"
