"""The closed loop on plants with internal states (``drive_plants``: Prandtl–Ishlinskii plays,
Bouc-Wen with creep, Bouc-Wen behind two poles), carried after the loop's seven: the plumbing
against classical plants, the dynamics against an independent SciPy loop, gradients against
finite differences, vmap against a loop. The plumbing, the gradient and vmap run Euler steps
(they do not depend on the integrator, and one stage compiles several times faster than six);
the comparisons with SciPy run DOPRI5."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference_loop import SINES, _sines, sampled_reference
from rounding import rounding_atol

from piezojax import LoopParams, Scenario, SimSettings, Squdel, SumOfSines, parameter_set, simulate
from piezojax.models.drive_plants import CreepPlantParams, PIPlantParams, TwoPolePlantParams
from piezojax.models.params import force_coefficients
from piezojax.sim.metrics import trajectory_metrics

STATES = ("f", "h", "u", "f_hat", "h_hat", "delta_hat", "int_e")
THRESHOLDS = np.array([0.5, 1.0, 2.0, 3.0])


def _pi(P, weights, w0, eps=1.0, z0=None):
    return PIPlantParams.create(alpha1=P.alpha1, alpha2=P.alpha2, p=P.p, c_ob=P.c_ob,
                                k_ob=P.k_ob, w0=w0, weights=weights, thresholds=THRESHOLDS,
                                eps=eps, z0=z0)  # fmt: skip


def _states(traj):
    return np.stack([np.asarray(traj[n]) for n in STATES], axis=1)


def _scenario():
    return Scenario.create(Squdel.create(), SumOfSines.create(**SINES))


@pytest.mark.parametrize("mode", [pytest.param("paper", marks=pytest.mark.slow), "sampled"])
def test_zero_play_weights_are_the_linear_plant(mode):
    """w = 0, w0 = d_p: Y = d_p u, so h' = 0: the classical plant with A = B = Gamma = 0."""
    P = parameter_set(1)
    lin = dataclasses.replace(P, A=jnp.zeros_like(P.A), B=jnp.zeros_like(P.B),
                              Gamma=jnp.zeros_like(P.Gamma))  # fmt: skip
    st = SimSettings(t_end=1.0, mode=mode, method="euler")
    model = LoopParams.create(P)
    a = simulate(dataclasses.replace(model, plant=lin), _scenario(), st)
    b = simulate(dataclasses.replace(model, plant=_pi(P, np.zeros(4), P.d_p)), _scenario(), st)
    for k in STATES:  # the same loop, arranged otherwise: rounding (rounding.rounding_atol)
        np.testing.assert_allclose(np.asarray(b[k]), np.asarray(a[k]), rtol=0,
                                   atol=rounding_atol(a[k], st), err_msg=k)  # fmt: skip


def _reference_rate(pi):
    w0, w, r, eps, d_p = (np.asarray(getattr(pi, n), float) for n in
                          ("w0", "weights", "thresholds", "eps", "d_p"))  # fmt: skip

    def rate(z, u, v):  # an independent NumPy play operator (logistic smoothing)
        sig = lambda x: 1.0 / (1.0 + math.exp(-x))  # noqa: E731
        dz = [max(v, 0.0) * sig((u - zi - ri) / eps) + min(v, 0.0) * sig((zi - u - ri) / eps)
              for zi, ri in zip(z, r, strict=True)]  # fmt: skip
        return d_p * v - (w0 * v + float(np.dot(w, dz))), dz

    c = force_coefficients(pi)
    coefs = {k: float(getattr(c, k)) for k in ("a1", "a2", "a3", "a4", "a5")}
    return coefs, rate


def test_sampled_mode_on_a_pi_plant_matches_solve_ivp():
    """Ts = 10 ms, DOPRI5 substeps of 1 ms, 2 s, plays smoothed by 1 V, the observer's model
    set 1 with Gamma = 0 (no |h-hat| kink): the field is analytic within each sample interval
    (v held), so the fixed-step loop must agree with DOP853 at 1e-12 to the Richardson bound."""
    P = parameter_set(1)
    z0 = np.array([0.1, -0.2, 0.0, 0.3])
    pi = _pi(P, np.array([0.3, 0.2, 0.2, 0.1]), 0.4, z0=z0)
    model = dataclasses.replace(P, Gamma=jnp.zeros_like(P.Gamma))
    params = dataclasses.replace(LoopParams.create(model), plant=pi)
    st = SimSettings(t_end=2.0, dt=1e-3, Ts=1e-2, mode="sampled")
    traj = simulate(params, _scenario(), st)
    half = simulate(params, _scenario(), st.replace(dt=5e-4))
    ref, _ = sampled_reference(params, lambda t, _: _sines(t), [1.5, 2.0, 0, 0, 0, 0, 0, *z0],
                               st.Ts, st.n_steps, plant=_reference_rate(pi))  # fmt: skip
    z, z_half = _states(traj), _states(half)
    scale = np.maximum(1.0, np.abs(ref[:, :7]).max(axis=0))
    tol = 4 * np.abs(z - z_half).max(axis=0) + 2e-10 * scale
    err = np.abs(z - ref[:, :7]).max(axis=0)
    assert np.all(err <= tol), dict(zip(STATES, zip(err, tol, strict=True), strict=True))
    assert err.max() < 1e-8
    assert np.ptp(np.asarray(traj["h"])) > 0.1  # the plays moved: h is not constant


def test_gradient_wrt_play_weights_matches_finite_differences():
    P = parameter_set(1)
    st = SimSettings(t_end=1.0, mode="sampled", method="euler")
    base = dataclasses.replace(LoopParams.create(P), plant=_pi(P, np.full(4, 0.2), 0.4))

    def ise(w):
        p = dataclasses.replace(base, plant=dataclasses.replace(base.plant, weights=w))
        return trajectory_metrics(simulate(p, _scenario(), st, check=False), 0.65)["ise"]

    w = base.plant.weights
    g = jax.jit(jax.grad(ise))(w)
    f = jax.jit(ise)
    assert np.all(np.isfinite(np.asarray(g)))
    h = 1e-6
    for i in range(4):
        e = jnp.zeros(4).at[i].set(h)
        fd = (float(f(w + e)) - float(f(w - e))) / (2 * h)
        assert float(g[i]) == pytest.approx(fd, rel=1e-5, abs=1e-12), i


@pytest.mark.slow
def test_vmap_over_pi_plants_equals_a_loop():
    P = parameter_set(1)
    st = SimSettings(t_end=0.5, mode="paper", method="euler")
    ws = np.array([[0.3, 0.2, 0.2, 0.1], [0.1, 0.1, 0.4, 0.2]])
    plants = [_pi(P, w, 0.4) for w in ws]
    base = LoopParams.create(P)
    batch = jax.tree.map(lambda *a: jnp.stack(a), *plants)
    out = jax.vmap(lambda pl: simulate(dataclasses.replace(base, plant=pl), _scenario(), st,
                                       check=False)["f"])(batch)  # fmt: skip
    for i, pl in enumerate(plants):
        f = simulate(dataclasses.replace(base, plant=pl), _scenario(), st)["f"]
        # batched against one: rounding (rounding.rounding_atol)
        np.testing.assert_allclose(np.asarray(out[i]), np.asarray(f), rtol=0,
                                   atol=rounding_atol(f, st))  # fmt: skip


def _loop_form(P):
    """Set 1 in the loop form q = A u - h: k = d_p - A, a = A B, g = A Gamma, B."""
    return dict(k=float(P.d_p - P.A), a=float(P.A * P.B), g=float(P.A * P.Gamma), B=float(P.B))


@pytest.mark.parametrize("mode", [pytest.param("paper", marks=pytest.mark.slow), "sampled"])
def test_creep_plant_without_creep_is_the_classical_plant(mode):
    """kc = 0 and q(0) = -h(0): the loop form of set 1 itself, in both loop modes (the paper
    mode's delayed h' too: d_p = k + a/B makes the loop's h the classical A u - q)."""
    P = parameter_set(1)
    cr = CreepPlantParams.create(alpha1=P.alpha1, alpha2=P.alpha2, p=P.p, c_ob=P.c_ob,
                                 k_ob=P.k_ob, kc=0.0, tau_c=1.0, x0=[-2.0, 0.0],
                                 **_loop_form(P))  # fmt: skip
    sc = Scenario.create(Squdel.create(), SumOfSines.create(**SINES), f0=1.5, h0=2.0)
    st = SimSettings(t_end=2.0, mode=mode, method="euler")
    base = LoopParams.create(P)
    a, b = simulate(base, sc, st), simulate(dataclasses.replace(base, plant=cr), sc, st)
    for k in STATES:  # the same loop, arranged otherwise: rounding (rounding.rounding_atol)
        np.testing.assert_allclose(np.asarray(b[k]), np.asarray(a[k]), rtol=0,
                                   atol=rounding_atol(a[k], st), err_msg=k)  # fmt: skip


def _bw_reference_rate(c, kind):
    k, a, g, B, kc, tau_c, tau1, d_p = (float(getattr(c, n)) for n in
                                        ("k", "a", "g", "B", "kc", "tau_c", "tau1", "d_p"))  # fmt: skip

    def rate(x, u, v):
        q, s = x
        dq = a * abs(v) * u - B * abs(v) * q + g * v * abs(u - (B / a) * q)
        if kind == "creep":
            ds = (kc * u - s) / tau_c
            dY = k * v + dq + ds
        else:
            ds = (k * u + q - s) / tau1
            dY = ds
        return d_p * v - dY, [dq, ds]

    return {n: float(getattr(c, n)) for n in ("a1", "a2", "a3", "a4", "a5")}, rate


@pytest.mark.parametrize("kind", ["creep", pytest.param("two_pole", marks=pytest.mark.slow)])
def test_creep_and_two_pole_plants_match_solve_ivp(kind):
    """As the PI test: Ts = 10 ms, DOPRI5 substeps, 2 s, the observer's model without Gamma, the
    plant's Bouc-Wen loop form without g (no |.| kink inside an interval: analytic, v held)."""
    P = parameter_set(1)
    lf = dict(_loop_form(P), g=0.0)
    common = dict(alpha1=P.alpha1, p=P.p, c_ob=P.c_ob, k_ob=P.k_ob, x0=[0.3, 0.1], **lf)
    if kind == "creep":
        plant = CreepPlantParams.create(alpha2=P.alpha2, kc=0.2, tau_c=0.3, **common)
    else:
        plant = TwoPolePlantParams.create(alpha2=5e-3, tau2=4e-3, **common)
    model = dataclasses.replace(P, Gamma=jnp.zeros_like(P.Gamma))
    params = dataclasses.replace(LoopParams.create(model), plant=plant)
    st = SimSettings(t_end=2.0, dt=1e-3, Ts=1e-2, mode="sampled")
    traj = simulate(params, _scenario(), st)
    half = simulate(params, _scenario(), st.replace(dt=5e-4))
    ref, _ = sampled_reference(params, lambda t, _: _sines(t), [1.5, 2.0, 0, 0, 0, 0, 0, 0.3, 0.1],
                               st.Ts, st.n_steps,
                               plant=_bw_reference_rate(force_coefficients(plant), kind))  # fmt: skip
    z, z_half = _states(traj), _states(half)
    scale = np.maximum(1.0, np.abs(ref[:, :7]).max(axis=0))
    tol = 4 * np.abs(z - z_half).max(axis=0) + 2e-10 * scale
    err = np.abs(z - ref[:, :7]).max(axis=0)
    assert np.all(err <= tol), dict(zip(STATES, zip(err, tol, strict=True), strict=True))
