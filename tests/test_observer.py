"""The observer of Theorem 1 (SPEC §2): S, K, the error eigenvalues, feasibility checks; and the
force-model coefficients of parameter set 1 (SPEC §1)."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from piezojax import (
    InfeasibleObserverError,
    ObserverGains,
    check_observer,
    error_eigenvalues,
    force_coefficients,
    observer_gain,
    parameter_set,
    solve_S,
)

EPS = np.finfo(np.float64).eps
C = np.array([[1.0, 0.0, 0.0]])

# (theta, l_o, k_o) with k_o l_o / theta^3 on both sides of 1 (S > 0 iff below 1) and far away.
GAIN_GRID = [
    (8.8, 10.2, None),  # nominal: ratio 0.9967
    (1.0, 1.0, 0.5),  # (k_o l_o = theta^3 exactly makes the 9x9 system singular: avoid)
    (2.0, 0.5, 3.0),
    (5.0, 2.0, 0.5 * 125 / 2.0),  # ratio 0.5
    (5.0, 2.0, 0.99 * 125 / 2.0),
    (5.0, 2.0, 1.01 * 125 / 2.0),  # just outside: S indefinite, still Hurwitz
    (5.0, 2.0, 2.0 * 125 / 2.0),
    (3.0, 7.0, 20.0),  # ratio 5.2 (cbrt(140)/2 = 2.6 < 3: Hurwitz)
]


def _gains(theta, l_o, k_o):
    return ObserverGains.create(theta, l_o, k_o)


def _lam(g):
    lo, ko = float(g.l_o), float(g.k_o)
    return np.array([[0, lo, 0], [0, 0, 1], [ko, 0, 0]], dtype=float)


def test_nominal_gains_match_spec():
    g = ObserverGains.create()
    # <= 4 roundings on each side, cancellation 100 - 38 (x1.6): 16 ulps
    np.testing.assert_allclose(float(g.k_o), 200 / 2 - 8.8**3 / (2 * 10.2), rtol=16 * EPS)
    np.testing.assert_allclose(float(g.k_o), 66.594510, atol=5e-7)  # SPEC prints 8 digits
    np.testing.assert_allclose(observer_gain(g), [26.4, 22.776471, 200.0], atol=5e-7)
    S = np.asarray(solve_S(g))
    lam = np.linalg.eigvalsh(S)
    # SPEC §2 prints the eigenvalues of S to 3-4 digits and the condition number as 6.5e4
    np.testing.assert_allclose(lam, [6.39e-4, 13.67, 41.56], rtol=2e-3)
    assert np.linalg.cond(S) == pytest.approx(6.5e4, rel=0.01)


@pytest.mark.parametrize("theta, l_o, k_o", GAIN_GRID)
def test_S_solves_the_lyapunov_equation(theta, l_o, k_o):
    g = _gains(theta, l_o, k_o)
    S = np.asarray(solve_S(g))
    Lam = _lam(g)
    res = float(g.theta) * S + Lam.T @ S + S @ Lam - C.T @ C
    # A backward-stable 9x9 solve leaves a residual ~ eps * ||M|| * ||S|| with
    # ||M|| <= theta + 2 max(l_o, k_o, 1); 100 eps of slack for the factorisation's growth.
    scale = (float(g.theta) + 2 * np.abs(Lam).max()) * np.abs(S).max()
    assert np.abs(res).max() <= 100 * EPS * scale
    np.testing.assert_array_equal(S, S.T)


@pytest.mark.parametrize("theta, l_o, k_o", GAIN_GRID)
def test_S_positive_definite_iff_l_o_below_theta3_over_k_o(theta, l_o, k_o):
    g = _gains(theta, l_o, k_o)
    lam_min = np.linalg.eigvalsh(np.asarray(solve_S(g)))[0]
    feasible = float(g.l_o) < float(g.theta) ** 3 / float(g.k_o)
    assert (lam_min > 0) == feasible, (lam_min, feasible)


@pytest.mark.parametrize("theta, l_o, k_o", GAIN_GRID)
def test_lyapunov_gain_equals_closed_form(theta, l_o, k_o):
    g = _gains(theta, l_o, k_o)
    K_closed = np.asarray(observer_gain(g, method="closed_form"))
    K_lyap = np.asarray(observer_gain(g, method="lyapunov"))
    # Two solves with S (the 9x9 one for S, then S K = e1): relative error ~ cond(S) * eps each;
    # a factor 100 covers the 9x9 system's own conditioning (nominal cond(S) = 6.5e4 -> 1.4e-9).
    cond = np.linalg.cond(np.asarray(solve_S(g)))
    np.testing.assert_allclose(K_lyap, K_closed, rtol=100 * cond * EPS)
    # and K = S^{-1} C^T really is what the closed form says
    np.testing.assert_allclose(np.asarray(solve_S(g)) @ K_closed, [1, 0, 0], atol=100 * cond * EPS)


def test_lyapunov_gain_is_differentiable_and_agrees():
    f_closed = lambda th: observer_gain(ObserverGains.create(th, 10.2, 66.0))  # noqa: E731
    f_lyap = lambda th: observer_gain(ObserverGains.create(th, 10.2, 66.0), "lyapunov")  # noqa: E731
    J_closed = jax.jacfwd(f_closed)(8.8)
    J_lyap = jax.jacrev(f_lyap)(8.8)
    # each entry <= 4 roundings on either side: 16 ulps
    np.testing.assert_allclose(J_closed, [3.0, 6 * 8.8 / 10.2, 3 * 8.8**2 / 10.2], rtol=16 * EPS)
    # implicit differentiation through two solves: cond(S)^2 eps at worst; cond ~ 4e4 here
    np.testing.assert_allclose(J_lyap, J_closed, rtol=1e-6)


def test_observer_gain_rejects_unknown_method():
    with pytest.raises(ValueError, match="closed_form"):
        observer_gain(ObserverGains.create(), method="pole_placement")


@pytest.mark.parametrize("theta, l_o, k_o", GAIN_GRID)
def test_error_eigenvalues_match_closed_form(theta, l_o, k_o):
    g = _gains(theta, l_o, k_o)
    th, lo, ko = float(g.theta), float(g.l_o), float(g.k_o)
    r = np.cbrt(ko * lo)
    expected = np.array([-th - r, -th + r / 2 + 1j * np.sqrt(3) / 2 * r,
                         -th + r / 2 - 1j * np.sqrt(3) / 2 * r])  # fmt: skip
    got = np.sort_complex(error_eigenvalues(g))
    # eigenvalues of a well-separated 3x3: error ~ eps * ||Lambda - K C||
    tol = 100 * EPS * max(1.0, np.abs(_lam(g)).max(), np.abs(observer_gain(g)).max())
    np.testing.assert_allclose(got, np.sort_complex(expected), atol=tol)
    # characteristic polynomial (lambda + theta)^3 + k_o l_o
    np.testing.assert_allclose(np.poly(got).real, np.poly(expected).real, rtol=1e-10)
    # independent of error_eigenvalues: eig of Lambda - K C with K from the Lyapunov solve
    K = np.asarray(observer_gain(g, "lyapunov"))
    np.testing.assert_allclose(
        np.sort_complex(np.linalg.eigvals(_lam(g) - np.outer(K, C))),
        np.sort_complex(expected),
        atol=1e-6 * max(1.0, r),
    )
    if lo < th**3 / ko:  # S > 0 implies every real part below -theta/2 (SPEC §2)
        assert np.all(got.real < -th / 2)


def test_nominal_error_eigenvalues_as_printed():
    got = np.sort_complex(error_eigenvalues(ObserverGains.create()))
    np.testing.assert_allclose(got, [-17.59, -4.40 - 7.61j, -4.40 + 7.61j], atol=6e-3)


def test_check_observer_accepts_nominal_without_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_observer(ObserverGains.create())  # l_o = 10.2 < theta^3/k_o = 10.233


def test_check_observer_warns_where_S_is_not_positive_definite():
    # theta = 5, l_o = 2, k_o just above theta^3/l_o: cbrt(k_o l_o)/2 = 2.5 < theta (Hurwitz)
    g = _gains(5.0, 2.0, 1.01 * 125 / 2.0)
    assert np.all(error_eigenvalues(g).real < 0)
    with pytest.warns(UserWarning, match="not positive definite"):
        check_observer(g)


@pytest.mark.parametrize(
    "theta, l_o, k_o",
    [
        (2.0, 10.0, 10.0),  # cbrt(100)/2 = 2.32 > theta: not Hurwitz
        (1.0, 8.0, 1.0),  # cbrt(8)/2 = 1 = theta: marginal, a pair on the imaginary axis
        (0.0, 1.0, 1.0),
        (1.0, -1.0, 1.0),
        (1.0, 1.0, float("nan")),
    ],
)
def test_check_observer_raises_for_non_hurwitz_or_invalid(theta, l_o, k_o):
    g = _gains(theta, l_o, k_o)
    with pytest.raises(InfeasibleObserverError):
        check_observer(g)
    if theta > 0 and l_o > 0 and np.isfinite(k_o):
        assert np.max(error_eigenvalues(g).real) >= -1e-12  # the check is right to refuse


def test_force_coefficients_set_1_match_spec():
    c = force_coefficients(parameter_set(1))
    got = [float(c.a1), float(c.a2), float(c.a3), float(c.a4), float(c.a5)]
    # SPEC §1 prints six decimals: half a unit of the last digit
    np.testing.assert_allclose(got, [1.035957, 0.828055, 0.221524, 0.768640, 0.205629], atol=5e-7)
    # the identity a2 a5 = a3 a4 (SPEC §7) holds exactly for any physical parameters
    # up to the rounding of 2 + 2 quotients and products on each side: 16 ulps
    np.testing.assert_allclose(got[1] * got[4], got[2] * got[3], rtol=16 * EPS)


def test_force_coefficients_float32_in_float32_out():
    c = force_coefficients(parameter_set(1, dtype=jnp.float32))
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(c))
