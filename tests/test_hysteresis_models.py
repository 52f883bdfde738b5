"""The models of ``piezojax.hysteresis_models`` and the generalized closed-loop plant (issue 6):
vector fields against independent references, the exponent's gradient at h = 0, the smoothed
play operator against the exact one, parameter recovery, and bit-identity of the default plant."""

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from rounding import rounding_atol
from scipy.integrate import solve_ivp
from scipy.signal import lsim

from piezojax.config.simulation import load_config
from piezojax.identify.engine import fit
from piezojax.identify.hysteresis import (
    DISPLACEMENT_2POLE,
    DISPLACEMENT_ASYM,
    DISPLACEMENT_CREEP,
    DISPLACEMENT_GBW,
    PRANDTL_ISHLINSKII,
    SPARSE_REGRESSION,
    U_REF,
    gbw_physical,
    prandtl_ishlinskii_model,
)
from piezojax.identify.model import FitOptions, Model, ParamSpec
from piezojax.identify.models import DISPLACEMENT, MODELS
from piezojax.identify.records import Record
from piezojax.identify.simulate import predict
from piezojax.models.bouc_wen import bouc_wen_rate
from piezojax.models.hysteresis import (
    abs_power_m1,
    generalized_bouc_wen_rate,
    play_initial_state,
    play_operator,
    play_rate,
)
from piezojax.models.params import GeneralizedPlantParams, force_coefficients, parameter_set
from piezojax.models.plant import force_rate, hysteresis_rate
from piezojax.sim.run import simulate
from piezojax.sim.settings import SimSettings

ROOT = pathlib.Path(__file__).resolve().parents[1]
BW = dict(alpha1=1.0, alpha2=0.01, k=0.13, a=1.5e-4, g=9e-6, B=1.1e-3, offset=-0.1, rho0=0.3,
          q0=-0.2)  # fmt: skip
OMEGA = 2 * np.pi


def sine_record(T=1.0, dt=2e-4, amp=120.0):
    t = np.arange(0.0, T + dt / 2, dt)
    return Record(t, amp * np.sin(OMEGA * t))


def reference(rhs, y0, T=1.0, dt=2e-4, amp=120.0):
    """solve_ivp (DOP853, rtol 1e-10) of rhs(t, x, u, du) with the exact sine input."""
    t = np.arange(0.0, T + dt / 2, dt)

    def f(tt, x):
        return rhs(tt, x, amp * np.sin(OMEGA * tt), amp * OMEGA * np.cos(OMEGA * tt))

    sol = solve_ivp(f, (0, t[-1]), y0, t_eval=t, method="DOP853", rtol=1e-10, atol=1e-12,
                    max_step=dt)  # fmt: skip
    return sol.y


def np_loop_q_rate(p, q, u, du, n=1.0):
    """The classical (n = 1) or generalized loop-form q' written out independently in NumPy."""
    A = p["a"] / p["B"]
    h = A * u - q
    Bn = p["a"] / (A**n * U_REF ** (n - 1))
    Gn = p["g"] / (A**n * U_REF ** (n - 1))
    return Bn * abs(du) * abs(h) ** (n - 1) * h + Gn * du * abs(h) ** n  # = A u' - h'


# Interpolation error of the linear input sampling: |u''| dt^2 / 8 ~ 2e-5 V, i.e. ~1e-6 of the
# output; rk4 at dt = 2e-4 s with alpha2 = 0.01 s is ~1e-9. Tolerance 1e-5 um on ~20 um.
TOL = 1e-5


def test_registered():
    for name in ("displacement_gbw", "displacement_asym", "displacement_creep",
                 "displacement_2pole", "prandtl_ishlinskii", "sparse_regression"):  # fmt: skip
        assert name in MODELS
        m = MODELS[name]
        assert set(s.name for s in m.defaults) == set(m.param_names)
        assert m.gauge and m.__doc__ is not None


@pytest.mark.parametrize("n", [1.0, 1.6, pytest.param(0.7, marks=pytest.mark.slow)])
def test_gbw_against_solve_ivp(n):
    p = dict(BW, n=n)
    rec = sine_record()
    y = predict(DISPLACEMENT_GBW, p, rec)

    def rhs(t, x, u, du):
        rho, q = x
        return [(p["k"] * u + q - rho) / p["alpha2"], np_loop_q_rate(p, q, u, du, n)]

    ref = reference(rhs, [p["rho0"], p["q0"]])
    np.testing.assert_allclose(y, ref[0] + p["offset"], atol=TOL)


def test_gbw_at_n1_is_the_classical_model():
    rec = sine_record()
    y1 = predict(DISPLACEMENT_GBW, dict(BW, n=1.0), rec)
    y0 = predict(DISPLACEMENT, BW, rec)
    # the same equations, rounded differently (x/U*U, exp(0 log|s|) = 1): rounding of 5000
    # rk4 steps (rounding.rounding_atol)
    np.testing.assert_allclose(y1, y0, rtol=0, atol=rounding_atol(y0, steps=y0.size - 1, stages=4))
    phys = gbw_physical(dict(BW, n=1.0))
    assert phys["B"] == pytest.approx(BW["B"]) and phys["Gamma"] == pytest.approx(
        BW["g"] / phys["A"]
    )


def test_generalized_law_at_n1_is_bitwise_classical():
    h = jnp.linspace(-3, 3, 13)
    v = jnp.linspace(-50, 40, 13)
    a = bouc_wen_rate(h, v, 0.4, 0.3, 0.01)
    b = generalized_bouc_wen_rate(h, v, 0.4, 0.3, 0.01, 1.0)
    assert np.array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("n", [0.5, 1.0, 2.5])
def test_gradient_in_n_finite_at_h0(n):
    def rate(n, h):
        return generalized_bouc_wen_rate(h, 3.0, 0.4, 0.3, 0.1, n)

    g_n, g_h = jax.grad(rate, argnums=(0, 1))(n, 0.0)
    assert np.isfinite(g_n) and g_n == 0.0
    assert np.isfinite(g_h)
    # and through the model's vector field at s = 0 (u = (B/a) q)
    p = {k: jnp.asarray(v) for k, v in dict(BW, n=n).items()}
    q = 0.5
    u = BW["B"] / BW["a"] * q

    def qdot(n):
        return DISPLACEMENT_GBW.vector_field(dict(p, n=n), (0.0, q), (u, 2.0))[1]

    assert np.isfinite(jax.grad(qdot)(n))


def test_gradient_in_n_matches_finite_differences():
    def rate(n):
        return generalized_bouc_wen_rate(0.7, -2.0, 0.4, 0.3, 0.1, n)

    for n in (0.6, 1.0, 1.8):
        g = jax.grad(rate)(n)
        eps = 1e-6
        fd = (rate(n + eps) - rate(n - eps)) / (2 * eps)
        np.testing.assert_allclose(g, fd, rtol=1e-7)  # central difference: O(eps^2) truncation
    w = jax.grad(lambda n: abs_power_m1(0.0, n))(0.5)
    assert w == 0.0


def test_asym_against_solve_ivp():
    p = dict(BW, k2=2e-5)
    y = predict(DISPLACEMENT_ASYM, p, sine_record())

    def rhs(t, x, u, du):
        rho, q = x
        return [(p["k"] * u + p["k2"] * u * u + q - rho) / p["alpha2"],
                np_loop_q_rate(p, q, u, du)]  # fmt: skip

    ref = reference(rhs, [p["rho0"], p["q0"]])
    np.testing.assert_allclose(y, ref[0] + p["offset"], atol=TOL)
    # the quadratic term makes the loop asymmetric: y(t + T/2) != -y(t) in steady state
    assert abs(p["k2"]) * 120**2 > 0.1


def test_creep_against_solve_ivp():
    p = dict(BW, kc=0.02, tau_c=0.4, c0=0.1)
    y = predict(DISPLACEMENT_CREEP, p, sine_record())

    def rhs(t, x, u, du):
        rho, q, c = x
        return [(p["k"] * u + q - rho) / p["alpha2"], np_loop_q_rate(p, q, u, du),
                (p["kc"] * u - c) / p["tau_c"]]  # fmt: skip

    ref = reference(rhs, [p["rho0"], p["q0"], p["c0"]])
    np.testing.assert_allclose(y, ref[0] + ref[2] + p["offset"], atol=TOL)


def test_two_pole_against_solve_ivp():
    p = dict(BW, tau2=3e-3, rho10=0.5)
    y = predict(DISPLACEMENT_2POLE, p, sine_record())

    def rhs(t, x, u, du):
        rho, rho1, q = x
        return [(rho1 - rho) / p["tau2"], (p["k"] * u + q - rho1) / p["alpha2"],
                np_loop_q_rate(p, q, u, du)]  # fmt: skip

    ref = reference(rhs, [p["rho0"], p["rho10"], p["q0"]])
    np.testing.assert_allclose(y, ref[0] + p["offset"], atol=TOL)


def test_sparse_regression_against_solve_ivp():
    p = dict(c0=-0.3, c1=-2.4, c2=0.6, c3=0.12, c4=-0.08, rho0=1.0)
    y = predict(SPARSE_REGRESSION, p, sine_record())

    def rhs(t, x, u, du):
        (rho,) = x
        return [p["c0"] + p["c1"] * rho + p["c2"] * u + p["c3"] * du + p["c4"] * rho * abs(rho)]

    ref = reference(rhs, [p["rho0"]])
    np.testing.assert_allclose(y, ref[0], atol=TOL)


def _play_model():
    return Model(
        name="play", param_names=("r", "eps", "z0"), initial_names=("z0",),
        state_names=("z",),
        vector_field=lambda p, x, w: (play_rate(x[0], w[0], w[1], p["r"], p["eps"]),),
        initial_state=lambda p: (p["z0"],), output=lambda p, x: x[0], input_name="u",
        output_name="z", input_unit="V", output_unit="V", input_sampling="linear",
        defaults=(ParamSpec("r", 1.0), ParamSpec("eps", 1.0), ParamSpec("z0", 0.0)), gauge="",
    )  # fmt: skip


def test_smoothed_play_converges_to_the_exact_play_operator():
    # piecewise-linear input (turning points at samples): the exact play operator is exact on it
    knots_t = np.array([0.0, 0.2, 0.35, 0.5, 0.6, 0.8, 1.0])
    knots_u = np.array([0.0, 100.0, 40.0, 80.0, -90.0, 20.0, -10.0])
    dt = 1e-4
    t = np.arange(0.0, 1.0 + dt / 2, dt)
    u = np.interp(t, knots_t, knots_u)
    r = 15.0
    exact = play_operator(u, r)
    errors = []
    for eps in (1.0, 0.1, 0.01):
        z = predict(_play_model(), dict(r=r, eps=eps, z0=0.0), Record(t, u), substeps=2)
        errors.append(float(np.max(np.abs(z - exact))))
    # Once moving, d = u - z - r obeys d' = u' (1 - S(d/eps)) ~ u' exp(-d/eps): the smoothed
    # operator lags the exact one by eps ln(1 + du/eps), du <= 190 V the input's travel.
    for eps, err in zip((1.0, 0.1, 0.01), errors, strict=True):
        assert err <= eps * (1 + np.log(1 + 190.0 / eps)), (eps, err)
    assert errors[2] < 0.15 * errors[0]


def test_play_initial_state_is_the_exact_history():
    for r in (0.0, 10.0, 50.0, 100.0, 140.0):
        for u_turn, u_start in ((-87.1, 118.2), (0.0, 0.0), (60.0, -20.0)):
            hist = np.concatenate([np.linspace(0, u_turn, 50), np.linspace(u_turn, u_start, 50)])
            z = play_operator(hist, r)[-1]
            assert float(play_initial_state(r, u_turn, u_start)) == pytest.approx(z, abs=1e-12)


def test_prandtl_ishlinskii_against_exact_plays_and_lag():
    model = prandtl_ishlinskii_model(4)
    w = dict(w0=0.08, w1=0.02, w2=0.01, w3=0.03)
    p = dict(alpha1=1.0, alpha2=5e-3, r_max=120.0, eps=0.01, u_turn=0.0, u_start=0.0,
             offset=0.2, rho0=0.0, **w)  # fmt: skip
    dt = 1e-4
    t = np.arange(0.0, 1.0 + dt / 2, dt)
    u = np.interp(t, [0, 0.25, 0.5, 0.75, 1.0], [0, 100, -100, 60, -30])
    y = predict(model, p, Record(t, u), substeps=2)
    drive = w["w0"] * u + sum(w[f"w{i}"] * play_operator(u, i * 120.0 / 4) for i in (1, 2, 3))
    _, rho, _ = lsim(([1.0], [p["alpha2"], 1.0]), drive, t)
    # smoothing: each play lags by <= eps (1 + ln(1 + 200 V/eps)) (see the play test), weighted
    tol = (w["w1"] + w["w2"] + w["w3"]) * p["eps"] * (1 + np.log(1 + 200.0 / p["eps"]))
    np.testing.assert_allclose(y, rho + p["offset"], atol=tol)
    assert PRANDTL_ISHLINSKII.state_names[0] == "rho" and len(PRANDTL_ISHLINSKII.state_names) == 12


@pytest.mark.slow
def test_gbw_parameter_recovery():
    """Noise-free synthetic record of the generalized model (n = 1.6): the fit from a generic
    guess (n = 1, the classical start) recovers n, the loop parameters and the physical
    parameters of the generalized Bouc-Wen law (A, d_p, B_n, Gamma_n, computed here from the
    true loop parameters independently of ``gbw_physical``).

    The fit runs as the CLI does, Adam's warm start then Levenberg-Marquardt from the default four
    starts, and keeps the best. Without the warm start, LM from the guess ends in a local
    minimum (n = 0.25-0.29, NRMSE 1e-2) or at the truth depending on the last bits of the
    rounding (the CPU's vector width, XLA's kernels), and the random starts of spread 0.3 land
    in the same minima; the warm start carries each of the four starts into the truth's basin,
    so no single start decides the result.

    Thresholds: at the truth the output error is the rounding of 1500 RK4 steps (<= 1500 x 4
    stages x ~2 ulp ~ 1e-12 of the output), the parameter errors that times the condition
    number of the relatively scaled Jacobian (~1.4e3): ~1e-9. Every local minimum seen has
    NRMSE >= 1e-2 and errors of >= 50 % in n, B, g. NRMSE 1e-7 and 1e-4 relative (1e-3 for
    B_n, Gamma_n, which carry |ln(A U)| ~ 2.6 times the error of n plus those of a and A) lie
    >= 1e4 from both."""
    dt = 1e-3
    t = np.arange(0.0, 1.5, dt)
    u = 120 * np.sin(2 * OMEGA * t) * np.minimum(t / 0.25, 1.0)
    true = dict(BW, n=1.6, rho0=0.0, q0=0.0)
    y = predict(DISPLACEMENT_GBW, true, Record(t, u))
    specs = dict(k=ParamSpec("k", 0.1, scale=0.1), n=ParamSpec("n", 1.0, 0.25, 4.0))
    opts = FitOptions(warm_start_steps=200, max_iterations=60, starts=4, progress=False)
    res = fit(DISPLACEMENT_GBW, [Record(t, u, y)], specs, opts)
    assert res.converged and res.nrmse < 1e-7
    for name in ("n", "alpha2", "k", "a", "g", "B", "offset"):
        assert res.params[name] == pytest.approx(true[name], rel=1e-4, abs=1e-9), name
    n, A = true["n"], true["a"] / true["B"]  # A > 0 here
    scale = A**n * U_REF ** (n - 1)  # h = A U s: |h|^(n-1) h = A^n U^n s|s|^(n-1)
    want = dict(A=A, d_p=true["k"] + A, B=true["a"] / scale, Gamma=true["g"] / scale, n=n)
    got = gbw_physical(res.params)
    for name, value in want.items():
        rel = 1e-3 if name in ("B", "Gamma") else 1e-4
        assert got[name] == pytest.approx(value, rel=rel), name


# --------------------------------------------------------------------------------------------
# The generalized closed-loop plant


@pytest.fixture(scope="module")
def paper():
    return load_config(ROOT / "configs" / "paper.toml")


@pytest.mark.parametrize("mode", [pytest.param("paper", marks=pytest.mark.slow), "sampled"])
def test_generalized_plant_defaults_are_classical(paper, mode):
    """At n = 1, d2 = 0 the generalized plant is the classical one: every signal to the
    rounding of two differently compiled programs (``rounding.rounding_atol``: bitwise equal
    under XLA:CPU's per-thunk runtime, not with the small-loop kernels that the tests run,
    ``xla_flags``, whose two kernels are contracted differently). An n or d2 off by 1e-9
    exceeds it."""
    s = paper.settings.replace(t_end=0.5)
    if mode == "sampled":
        s = s.replace(mode="sampled", method="rk4")
    p = paper.params
    ref = simulate(p, paper.scenario, s)
    for gp in (GeneralizedPlantParams.from_plant(p.plant),
               GeneralizedPlantParams.create(n=1.0, d2=0.0, **p.plant.as_dict())):  # fmt: skip
        traj = simulate(dataclasses.replace(p, plant=gp), paper.scenario, s)
        for k in ref.signals:
            want = np.asarray(ref[k])
            np.testing.assert_allclose(np.asarray(traj[k]), want, rtol=0,
                                       atol=rounding_atol(want, s), err_msg=k)  # fmt: skip


def test_generalized_force_model_against_actuator_and_object():
    """f' of the generalized plant (n, d2) against the actuator and object equations integrated
    directly in rho (SPEC §1 before elimination), open loop with a sine voltage."""
    P = GeneralizedPlantParams.create(n=1.4, d2=3e-3, **parameter_set(1).as_dict())
    c = force_coefficients(P)
    d = {k: float(v) for k, v in P.as_dict().items()}
    amp, om = 5.0, 3.0
    # the model's rates, one compiled call per evaluation of the right-hand side
    rates = jax.jit(lambda f, h, u, v: (force_rate(c, f, u, v, hysteresis_rate(c, h, v), h, 0.0),
                                        hysteresis_rate(c, h, v)))  # fmt: skip

    def rhs_force(t, x):
        f, h = x
        u, v = amp * np.sin(om * t), amp * om * np.cos(om * t)
        return [float(r) for r in rates(f, h, u, v)]

    def rhs_rho(t, x):
        rho, h = x
        u, v = amp * np.sin(om * t), amp * om * np.cos(om * t)
        hd = (
            v * d["A"]
            - d["B"] * abs(v) * abs(h) ** (d["n"] - 1) * h
            - d["Gamma"] * v * abs(h) ** d["n"]
        )
        rho_d = (d["d_p"] * u + d["d2"] * u * u - h - d["p"] * d["k_ob"] * rho
                 - d["alpha1"] * rho) / (d["alpha2"] + d["p"] * d["c_ob"])  # fmt: skip
        return [rho_d, hd]

    T = np.linspace(0, 3, 301)
    h0 = 0.3
    b = solve_ivp(rhs_rho, (0, 3), [0.0, h0], t_eval=T, rtol=1e-10, atol=1e-12)
    rho, h = b.y
    rho_d = np.array([rhs_rho(tt, x)[0] for tt, x in zip(T, b.y.T, strict=True)])
    F = d["c_ob"] * rho_d + d["k_ob"] * rho
    # F(0) = c_ob rho'(0) != 0: start the force model there
    a = solve_ivp(rhs_force, (0, 3), [F[0], h0], t_eval=T, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(a.y[0], F, atol=1e-7)


@pytest.mark.slow
def test_generalized_plant_gradient_in_n(paper):
    s = paper.settings.replace(t_end=0.2, mode="sampled", method="rk4")
    p = paper.params

    def ise(n):
        gp = GeneralizedPlantParams.from_plant(p.plant, n=n)
        traj = simulate(dataclasses.replace(p, plant=gp), paper.scenario, s, check=False)
        return jnp.sum(traj["e"] ** 2) * s.period

    g = jax.jit(jax.grad(ise))(1.0)
    assert np.isfinite(g)
    ise = jax.jit(ise)
    fd = (ise(1.0 + 1e-5) - ise(1.0 - 1e-5)) / 2e-5
    np.testing.assert_allclose(g, fd, rtol=1e-4)


def test_generalized_plant_differs_when_not_classical(paper):
    s = SimSettings(t_end=0.5, dt=1e-3, mode="sampled", method="rk4")
    p = paper.params
    a = simulate(p, paper.scenario, s)
    gp = GeneralizedPlantParams.from_plant(p.plant, n=1.5, d2=0.01)
    b = simulate(dataclasses.replace(p, plant=gp), paper.scenario, s)
    assert not np.allclose(np.asarray(a["f"]), np.asarray(b["f"]))
