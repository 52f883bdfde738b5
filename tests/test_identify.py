"""Identification engine: reparametrisation, simulation against solve_ivp, exact Jacobians
against finite differences, parameter recovery, multi-record fits, identifiability warnings."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from piezojax.identify.engine import fit
from piezojax.identify.model import FitError, FitOptions, Model, ParamSpec
from piezojax.identify.models import (
    DISPLACEMENT,
    FORCE,
    OSCILLATOR,
    displacement_from_physical,
    displacement_physical,
    force_combinations,
    force_physical,
)
from piezojax.identify.records import Record
from piezojax.identify.simulate import predict, simulate_record, stage_inputs
from piezojax.models.bouc_wen import bouc_wen_rate
from piezojax.models.params import force_coefficients, parameter_set
from piezojax.sim.integrate import RK4

FAST = FitOptions(progress=False, warm_start_steps=20, starts=2, max_iterations=60)


def multisine(t, amplitude=30.0, seed=1):
    rng = np.random.default_rng(seed)
    freqs = np.array([0.13, 0.31, 0.57, 0.93, 1.41, 2.17, 3.3])
    ph = rng.uniform(0, 2 * np.pi, freqs.size)
    return amplitude * np.sin(2 * np.pi * freqs[:, None] * t[None] + ph[:, None]).sum(0) / 2


def force_truth(number):
    c = force_coefficients(parameter_set(number))
    p = force_combinations(c)
    p.update(delta=0.0, f0=0.5, h0=0.3 * float(c.a5))
    return p


# -- reparametrisation -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "spec",
    [ParamSpec("a", 2.0, 0.0, math.inf), ParamSpec("a", 2.0, -math.inf, 5.0),
     ParamSpec("a", 2.0, 1.0, 3.0), ParamSpec("a", 2.0), ParamSpec("a", 0.0, scale=0.1)],
)  # fmt: skip
def test_unconstrained_round_trip_and_guess_at_zero(spec):
    x = np.array([spec.value, spec.value * 1.1 + 0.01])
    z = spec.to_unconstrained(x)
    np.testing.assert_allclose(np.asarray(spec.from_unconstrained(jnp.asarray(z))), x, rtol=1e-12)
    if not (math.isfinite(spec.lower) and math.isfinite(spec.upper)):
        assert abs(spec.to_unconstrained(np.float64(spec.value))) < 1e-15


def test_lower_bounded_coordinate_is_relative():
    # A = 5e4 and c = 10: one unit of z is the same relative change for both (conditioning).
    for v in (5e4, 10.0):
        s = ParamSpec("p", v, 0.0, math.inf)
        assert float(s.from_unconstrained(jnp.asarray(0.1))) == pytest.approx(v * math.exp(0.1))


@pytest.mark.parametrize(
    "kw, needle",
    [(dict(value=5.0, lower=0.0, upper=1.0), "not strictly inside"),
     (dict(value=0.0, lower=0.0, upper=1.0), "not strictly inside"),
     (dict(value=0.5, lower=1.0, upper=0.0), "lower < upper"),
     (dict(value=0.5, scale=-1.0), "scale")],
)  # fmt: skip
def test_bad_spec(kw, needle):
    with pytest.raises(FitError, match=needle):
        ParamSpec("A", **kw).check()


# -- simulation ------------------------------------------------------------------------------


def test_force_model_agrees_with_solve_ivp():
    """RK4 against an adaptive solver on the same piecewise-linear input, the reference
    integrated interval by interval (its steps end at the input's slope changes, and its
    tolerance, rtol = atol = 1e-12, is far below RK4's error). Where h changes sign inside a step the |h| kink lowers
    RK4's local order to 2, so the global error is only O(dt^2) there and does not shrink
    regularly from one step to half of it; the check is: error below 2e-6 of the output's range
    at 1 ms, and at least 3x smaller with four substeps (0.25 ms; 16x for an O(dt^2) error)."""
    dt = 1e-3
    t = np.arange(0, 1.0, dt)
    u = multisine(t)
    p = force_truth(1)
    c = (p["a1"], p["a2"], p["a3"], p["Ahat"], p["B"], p["Gammahat"])

    def rhs(s, x, k):
        a1, a2, a3, A, B, G = c
        du = (u[k + 1] - u[k]) / dt
        uu = u[k] + du * (s - t[k])
        hr = A * du - B * abs(du) * x[1] - G * du * abs(x[1])
        return [-a1 * x[0] + a2 * du + a3 * uu - (a2 / a3) * hr - x[1], hr]

    x, ref = [p["f0"], p["h0"]], [p["f0"]]
    for k in range(t.size - 1):
        sol = solve_ivp(rhs, (t[k], t[k + 1]), x, args=(k,), rtol=1e-12, atol=1e-12,
                        method="DOP853")  # fmt: skip
        x = sol.y[:, -1]
        ref.append(x[0])
    ref = np.asarray(ref)
    scale = np.abs(ref).max()
    err1 = np.abs(predict(FORCE, p, Record(t, u)) - ref).max() / scale
    err4 = np.abs(predict(FORCE, p, Record(t, u), substeps=4) - ref).max() / scale
    assert err1 < 2e-6 and err4 < err1 / 3, (err1, err4)


def test_fourier_sampling_is_exact_for_a_periodic_sine():
    n, dt = 64, 0.01
    t = np.arange(n) * dt
    w = 2 * np.pi * 3 / (n * dt)
    su, sdu = stage_inputs(np.sin(w * t), dt, "fourier", RK4, 2)
    ts = t[:-1, None, None] + dt * (np.arange(2)[:, None] + np.asarray(RK4.c)[None]) / 2
    np.testing.assert_allclose(su, np.sin(w * ts), atol=1e-12)
    np.testing.assert_allclose(sdu, w * np.cos(w * ts), atol=1e-10)


def test_fourier_sampling_refuses_dopri5():
    from piezojax.sim.integrate import DOPRI5

    with pytest.raises(FitError, match="fourier"):
        stage_inputs(np.zeros(16), 0.1, "fourier", DOPRI5, 1)


# -- exact Jacobians against finite differences ------------------------------------------------


@pytest.mark.parametrize(
    "model, p, u_amp, dt",
    [(FORCE, force_truth(3), 30.0, 2e-3),
     (DISPLACEMENT, dict(alpha1=1.0, alpha2=2e-3, k=0.05, a=2e-3, g=5e-4, B=0.02, offset=0.3,
                         rho0=0.1, q0=-0.2), 100.0, 2e-4),
     (OSCILLATOR, dict(m=2.0, c=10.0, k=5e4, A=5e4, B=800.0, Gamma=-1100.0, y0=1e-5,
                       yd0=1e-3, z0=0.1), 50.0, 1 / 750)],
)  # fmt: skip
def test_output_jacobian_matches_central_differences(model, p, u_amp, dt):
    """jacfwd through the scan against central differences with relative step 1e-6:
    truncation O(1e-12) relative, rounding O(1e-16/1e-6) = 1e-10 relative to the output."""
    t = np.arange(0, 400) * dt
    u = multisine(t / t[-1] * 2.0, amplitude=u_amp)
    su, sdu = (jnp.asarray(a) for a in stage_inputs(u, dt, "linear", RK4, 2))
    names = [n for n in model.param_names if n != "alpha1"]

    def out(x):
        q = dict(p, **dict(zip(names, x, strict=True)))
        return simulate_record(model, q, su, sdu, dt, RK4, 2)

    out = jax.jit(out)
    x0 = jnp.asarray([p[n] for n in names], dtype=float)
    J = np.asarray(jax.jacfwd(out)(x0))
    scale = np.abs(np.asarray(out(x0))).max()
    for i, n in enumerate(names):
        h = 1e-6 * max(abs(float(x0[i])), 1e-3)
        e = np.zeros(len(names))
        e[i] = h
        fd = (np.asarray(out(x0 + e)) - np.asarray(out(x0 - e))) / (2 * h)
        err = np.abs(J[:, i] - fd).max() * max(abs(float(x0[i])), 1e-3) / scale
        assert err < 1e-6, (n, err)


def test_reverse_and_forward_gradients_agree():
    t = np.arange(0, 300) * 2e-3
    u = multisine(t)
    su, sdu = (jnp.asarray(a) for a in stage_inputs(u, 2e-3, "linear", RK4, 1))
    p = force_truth(1)

    def loss(a1):
        return jnp.sum(simulate_record(FORCE, dict(p, a1=a1), su, sdu, 2e-3, RK4, 1) ** 2)

    g_rev = jax.grad(loss)(1.0)
    g_fwd = jax.jacfwd(loss)(1.0)
    assert float(g_rev) == pytest.approx(float(g_fwd), rel=1e-10)


# -- recovery ---------------------------------------------------------------------------------


@pytest.mark.parametrize("number", [1, pytest.param(3, marks=pytest.mark.slow)])
def test_noise_free_recovery_of_the_force_model(number):
    """Same discretisation for data and model: the optimum is exact, so the tolerance is the
    convergence tolerance (the issue's 1e-4 is the target; this gets ~1e-10)."""
    t = np.arange(0, 6.0, 2e-3)
    u = multisine(t, amplitude=60.0)
    truth = force_truth(number)
    y = predict(FORCE, truth, Record(t, u))
    res = fit(FORCE, [Record(t, u, y)], None, FAST)
    assert res.converged, res.message
    got = res.scalar_params()
    for n in ("a1", "a2", "a3", "Ahat", "B", "Gammahat", "f0", "h0"):
        assert abs(got[n] - truth[n]) <= 1e-6 * abs(truth[n]), (n, got[n], truth[n])
    assert res.rmse < 1e-8 * np.std(y)
    assert res.std_errors["delta"] is None and res.params["delta"] == 0.0


def test_force_physical_inverts_the_combinations():
    P = parameter_set(1)
    phys = force_physical(force_combinations(force_coefficients(P)), d_p=float(P.d_p))
    for n, v in P.as_dict().items():
        assert phys[n] == pytest.approx(v, rel=1e-12), n


@pytest.mark.slow
def test_two_records_of_different_lengths_share_parameters_and_own_initial_states():
    truth = force_truth(1)
    recs = []
    for i, (T, h0) in enumerate([(4.0, 0.02), (3.0, -0.05)]):
        t = np.arange(0, T, 2e-3)
        u = multisine(t, amplitude=60.0, seed=i + 3)
        y = predict(FORCE, dict(truth, h0=h0, f0=0.1 * i), Record(t, u))
        recs.append(Record(t, u, y))
    res = fit(FORCE, recs, None, FAST)
    assert res.converged
    assert res.params["h0"] == pytest.approx([0.02, -0.05], rel=1e-6)
    assert res.params["a3"] == pytest.approx(truth["a3"], rel=1e-7)
    assert "h0[1]" in res.free_names


@pytest.mark.slow
def test_noisy_fit_error_bars_cover_the_truth():
    """1 % white output noise: every identifiable parameter within 3 reported sigma (one seed;
    the 50-seed coverage study of SPEC §7 is experiments/fit_force_recovery.py)."""
    t = np.arange(0, 6.0, 2e-3)
    u = multisine(t, amplitude=60.0)
    truth = force_truth(3)
    y = predict(FORCE, truth, Record(t, u))
    y = y + 0.01 * np.std(y) * np.random.default_rng(0).standard_normal(y.size)
    res = fit(FORCE, [Record(t, u, y)], None, FAST)
    got = res.scalar_params()
    for n in ("a1", "a2", "a3", "Ahat", "B", "Gammahat"):
        assert abs(got[n] - truth[n]) < 3 * res.std_errors[n], n
    assert res.nrmse == pytest.approx(0.01, rel=0.1)


# -- the engine on a model it has never seen; identifiability diagnostics ----------------------

GAUGED = Model(
    name="gauged", param_names=("a", "b", "x0"), initial_names=("x0",), state_names=("x",),
    vector_field=lambda p, x, w: (-(p["a"] * p["b"]) * x[0] + w[0],),
    initial_state=lambda p: (p["x0"],), output=lambda p, x: x[0], input_name="u",
    output_name="y", input_unit="V", output_unit="V", input_sampling="linear",
    defaults=(ParamSpec("a", 1.5, 0.0, math.inf), ParamSpec("b", 1.0, 0.0, math.inf),
              ParamSpec("x0", 0.0, fixed=True)),
    gauge="none: a and b enter only as a*b",
)  # fmt: skip


@pytest.mark.slow
def test_a_gauge_left_free_is_reported():
    t = np.arange(0, 5.0, 1e-2)
    u = np.sin(3 * t) + np.sin(0.7 * t)
    y = predict(GAUGED, dict(a=2.0, b=1.0, x0=0.0), Record(t, u))
    with pytest.warns(UserWarning, match="near-collinear|rank deficient"):
        res = fit(GAUGED, [Record(t, u, y)], None, FAST)
    assert res.scalar_params()["a"] * res.scalar_params()["b"] == pytest.approx(2.0, rel=1e-8)
    assert "a" in res.near_null and "b" in res.near_null


def test_fixing_the_gauge_makes_it_unique():
    t = np.arange(0, 5.0, 1e-2)
    u = np.sin(3 * t) + np.sin(0.7 * t)
    y = predict(GAUGED, dict(a=2.0, b=1.0, x0=0.0), Record(t, u))
    res = fit(GAUGED, [Record(t, u, y)], dict(b=ParamSpec("b", 1.0, fixed=True)), FAST)
    assert res.scalar_params()["a"] == pytest.approx(2.0, rel=1e-9)
    assert not res.warnings


QUADRATIC = Model(
    name="quadratic", param_names=("a", "b1", "b2", "x0"), initial_names=("x0",),
    state_names=("x",),
    vector_field=lambda p, x, w: (-p["a"] * x[0] + p["b1"] * w[0] + p["b2"] * w[0] ** 2,),
    initial_state=lambda p: (p["x0"],), output=lambda p, x: x[0], input_name="u",
    output_name="y", input_unit="V", output_unit="V", input_sampling="linear",
    defaults=(ParamSpec("a", 1.5, 0.0, math.inf), ParamSpec("b1", 1.0),
              ParamSpec("b2", 0.1, 0.0, math.inf), ParamSpec("x0", 0.0, fixed=True)),
    gauge="none",
)  # fmt: skip


def test_a_parameter_that_ends_at_its_bound_is_held_there_for_the_others_error_bars():
    # The data's b2 = -0.3 lies outside b2 >= 0: the constrained optimum is b2 = 0, reached
    # as z -> -inf. There b2 has no symmetric error bar, and the others' must be those of the
    # same fit with b2 fixed at 0 (counted out of the degrees of freedom too). Before, b2
    # counted as free: a zero-scaled column (every bar infinite, a PI fit) or, at exactly 0,
    # bars widened by a direction the bound forbids.
    t = np.arange(0, 5.0, 1e-2)
    u = np.sin(3 * t) + np.sin(0.7 * t)
    y = predict(QUADRATIC, dict(a=2.0, b1=1.0, b2=-0.3, x0=0.0), Record(t, u))
    y = y + 0.01 * np.random.default_rng(0).standard_normal(t.size)
    free = fit(QUADRATIC, [Record(t, u, y)], None, FAST)
    held = fit(QUADRATIC, [Record(t, u, y)], dict(b2=ParamSpec("b2", 0.0, fixed=True)), FAST)
    assert free.converged and free.at_bound == {"b2": "lower"} and held.at_bound == {}
    assert math.isnan(free.std_errors["b2"]) and free.scalar_params()["b2"] <= 1e-6
    assert any("b2 at its lower bound 0" in w for w in free.warnings), free.warnings
    # both stop within ftol of the same minimum in cost, so within about sqrt(ftol) in x
    tol = math.sqrt(FAST.ftol)
    for n in ("a", "b1"):
        assert free.scalar_params()[n] == pytest.approx(held.scalar_params()[n], rel=tol)
        assert free.std_errors[n] == pytest.approx(held.std_errors[n], rel=tol)
    assert not any("rank deficient" in w for w in free.warnings)


@pytest.mark.slow  # the CLI's twin runs by default (test_hostile_identify)
def test_non_convergence_is_said():
    t = np.arange(0, 4.0, 2e-3)
    u = multisine(t, amplitude=60.0)
    y = predict(FORCE, force_truth(1), Record(t, u))
    opts = FitOptions(progress=False, warm_start_steps=0, starts=1, max_iterations=1)
    with pytest.warns(UserWarning, match="did not converge"):
        res = fit(FORCE, [Record(t, u, y)], None, opts)
    assert not res.converged


def test_multistart_runs_every_start_and_keeps_the_best():
    t = np.arange(0, 5.0, 1e-2)
    u = np.sin(3 * t) + np.sin(0.7 * t)
    y = predict(GAUGED, dict(a=2.0, b=1.0, x0=0.0), Record(t, u))
    specs = dict(b=ParamSpec("b", 1.0, fixed=True))
    starts = np.array([[0.5], [1.9], [8.0]])
    res = fit(GAUGED, [Record(t, u, y)], specs, FAST, starts=starts)
    assert res.start_costs.shape == (3,)
    assert res.cost == pytest.approx(res.start_costs.min())


def test_bad_fit_inputs():
    t = np.arange(0, 1.0, 1e-2)
    rec = Record(t, np.sin(t), np.sin(t))
    with pytest.raises(FitError, match="unknown parameter 'q'"):
        fit(FORCE, [rec], dict(q=ParamSpec("q", 1.0)), FAST)
    with pytest.raises(FitError, match="not strictly inside"):
        fit(FORCE, [rec], dict(a1=ParamSpec("a1", -1.0, 0.0, math.inf)), FAST)
    with pytest.raises(FitError, match="no output"):
        fit(FORCE, [Record(t, np.sin(t))], None, FAST)
    with pytest.raises(FitError, match="too few samples"):
        fit(FORCE, [Record(t[:5], t[:5], t[:5])], None, FAST)


# -- the displacement model's loop form ---------------------------------------------------------


def _classical_displacement():
    """The displacement model in the classical coordinates (d_p, A, B, Gamma, h): the
    reference the loop form must reproduce."""

    def field(p, x, w):
        rho, h = x
        u, du = w
        h_rate = bouc_wen_rate(h, du, p["A"], p["B"], p["Gamma"])
        return ((p["d_p"] * u - h - p["alpha1"] * rho) / p["alpha2"], h_rate)

    return Model(name="classical", param_names=("alpha1", "alpha2", "d_p", "A", "B", "Gamma",
                 "offset", "rho0", "h0"), initial_names=("rho0", "h0"), state_names=("rho", "h"),
                 vector_field=field, initial_state=lambda p: (p["rho0"], p["h0"]),
                 output=lambda p, x: x[0] + p["offset"], input_name="voltage",
                 output_name="displacement", input_unit="V", output_unit="um",
                 input_sampling="linear", defaults=(), gauge="")  # fmt: skip


CLASSICAL = dict(alpha1=1.0, alpha2=2e-3, d_p=0.27, A=0.14, B=1e-3, Gamma=6e-5, offset=-0.1,
                 rho0=0.0, h0=0.0)  # fmt: skip


def test_loop_form_is_the_classical_model():
    """Same output (to rounding) as h' = A u' - B|u'|h - Gamma u'|h| in (d_p, A, B, Gamma), with
    h(0) != 0; displacement_physical inverts displacement_from_physical."""
    t = np.arange(0, 3.0, 5e-4)
    u = 150.0 * np.sin(2 * np.pi * t) + 20.0 * np.sin(2 * np.pi * 3.1 * t)
    phys = dict(CLASSICAL, h0=0.7, Gamma=-4e-4)
    loop = displacement_from_physical(**phys)
    y_ref = predict(_classical_displacement(), phys, Record(t, u))
    y = predict(DISPLACEMENT, loop, Record(t, u))
    assert np.max(np.abs(y - y_ref)) < 1e-9 * np.max(np.abs(y_ref))
    back = displacement_physical(dict(loop, q0=[loop["q0"]]))
    for n in ("alpha2", "d_p", "A", "B", "Gamma", "h0"):
        assert back[n] == pytest.approx(phys[n], rel=1e-12), n


def test_loop_form_is_regular_at_the_quadratic_limit():
    """At B = 0 the loop form is q' = a|u'|u + g u'|u| (A, d_p infinite in the classical
    coordinates), and its output is continuous in B there."""
    t = np.arange(0, 2.0, 5e-4)
    u = 150.0 * np.sin(2 * np.pi * t)
    p = dict(alpha1=1.0, alpha2=2e-3, k=0.13, a=1.5e-4, g=1e-5, B=0.0, offset=0.0, rho0=0.0,
             q0=0.0)  # fmt: skip
    y0 = predict(DISPLACEMENT, p, Record(t, u))
    y1 = predict(DISPLACEMENT, dict(p, B=1e-9), Record(t, u))
    assert np.all(np.isfinite(y0)) and np.max(np.abs(y1 - y0)) < 1e-5
    assert math.isinf(displacement_physical(dict(p, q0=[0.0]))["A"])


@pytest.mark.slow
def test_displacement_recovery_near_the_quadratic_limit():
    """Synthetic data with B |u| << 1 (where the classical coordinates slide along a valley):
    the loop form converges and recovers k, a, g, B, alpha2 (noise-free, RK4, the fit's own
    discretisation)."""
    t = np.arange(0, 3.0, 1e-3)
    u = 150.0 * np.sin(2 * np.pi * t) * np.minimum(t / 0.5, 1.0) + 10.0 * np.sin(2 * np.pi * 4 * t)
    truth = displacement_from_physical(**dict(CLASSICAL, A=2.6, d_p=2.73, B=6e-5, Gamma=-4e-7))
    y = predict(DISPLACEMENT, truth, Record(t, u))
    res = fit(DISPLACEMENT, [Record(t, u, y)], None,
              FitOptions(progress=False, warm_start_steps=20, starts=1, max_iterations=80))  # fmt: skip
    assert res.converged, res.message
    p = res.scalar_params()
    for n in ("alpha2", "k", "a", "B", "offset"):
        assert p[n] == pytest.approx(truth[n], rel=1e-5, abs=1e-9), n
    assert p["g"] == pytest.approx(truth["g"], rel=1e-4)
