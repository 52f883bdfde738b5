"""The non-smooth primitives: values, and gradients that stay finite at every kink (STYLE.md).

Kinks tested: $|v|$ at $v = 0$ (Bouc-Wen), the saturation corners $s = \\pm L$, the clip corners,
the barrier $e/(l^2 - e^2)$ at $|e| = l$ and beyond, ``sign`` with $\\epsilon = 0$ and $> 0$, and the
barrier-Lyapunov law through all of them. Away from the kinks ``jax.test_util.check_grads``
compares forward and reverse derivatives with finite differences.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from piezojax import (
    ControllerGains,
    barrier_ratio,
    bouc_wen_rate,
    control_law,
    force_coefficients,
    parameter_set,
    saturation,
)
from piezojax.models.nonsmooth import BARRIER_FLOOR, clip, sign

L, M = 7.0, 7.1


def _all_grads_finite(f, *args):
    """Gradient of a scalar ``f`` w.r.t. every argument, forward and reverse, all finite."""
    argnums = tuple(range(len(args)))
    rev = jax.jit(jax.grad(f, argnums=argnums))(*args)
    fwd = jax.jit(jax.jacfwd(f, argnums=argnums))(*args)
    for r, w in zip(rev, fwd, strict=True):
        assert np.isfinite(r) and np.isfinite(w), (args, r, w)
        # forward and reverse mode must pick the same convention at the kink (up to roundoff:
        # the two modes sum the same terms in a different order)
        np.testing.assert_allclose(r, w, rtol=1e-12, atol=1e-14)
    return rev


# --- saturation -------------------------------------------------------------------------------


def test_saturation_values_match_spec():
    s = jnp.linspace(-30.0, 30.0, 2001)
    sig = saturation(s, L, M)
    c = np.pi / (2 * (M - L))
    a = np.abs(np.asarray(s))
    expected = np.where(a <= L, s, np.sign(s) * (L + np.tanh(c * (a - L)) / c))
    # |sigma| <= M ~ 7: tanh (<= 2 ulps in XLA and NumPy) and 4 roundings each side, 16 ulps
    np.testing.assert_allclose(sig, expected, rtol=0, atol=16 * np.finfo(float).eps * M)
    # odd, non-decreasing, bounded by L + 2 (M - L)/pi < M
    np.testing.assert_allclose(saturation(-s, L, M), -sig, atol=0)
    assert np.all(np.diff(np.asarray(sig)) >= 0)
    bound = L + 2 * (M - L) / np.pi
    assert np.max(np.abs(sig)) <= bound < M


@pytest.mark.parametrize("s", [L, -L, 0.0, np.nextafter(L, 0.0), np.nextafter(L, 10.0)])
def test_saturation_gradient_finite_and_continuous_at_corners(s):
    g = _all_grads_finite(saturation, s, L, M)
    # sigma is C^1: the slope is 1 on both sides of the corner (the tanh branch starts at
    # sech^2(0) = 1), so the derivative w.r.t. s is 1 at and next to |s| = L.
    np.testing.assert_allclose(g[0], 1.0, rtol=1e-12)


def test_saturation_check_grads_away_from_corners():
    # eps = 1e-5: central-difference truncation ~eps^2 |sigma'''| ~ 1e-10 c^2 ~ 2.5e-8, roundoff
    # ~1e-16/eps = 1e-11; check_grads' default float64 tolerance (1e-5 relative) covers both.
    # One elementwise call covers all points (check_grads draws a random tangent over the vector).
    s = jnp.array([-20.0, -7.05, -3.0, 0.5, 6.9, 7.02, 12.0])  # each >= 0.02 from a corner
    check_grads(jax.jit(saturation), (s, L, M), order=1, modes=("fwd", "rev"), eps=1e-5)


# --- |v| in the Bouc-Wen law ------------------------------------------------------------------


@pytest.mark.parametrize("h", [-1.0, 0.0, 2.0])
def test_bouc_wen_gradient_finite_at_zero_rate(h):
    P = parameter_set(1)
    A, B, G = float(P.A), float(P.B), float(P.Gamma)
    f = lambda v, h: bouc_wen_rate(h, v, P.A, P.B, P.Gamma)  # noqa: E731
    g = _all_grads_finite(f, 0.0, h)
    # dh'/dv at v = 0 is A - s B h - Gamma |h| for some s in [-1, 1] (a subgradient of |v|; JAX
    # 0.10 takes d|v|/dv = 1 at 0). Both one-sided derivatives bound it.
    left, right = A + B * h - G * abs(h), A - B * h - G * abs(h)
    assert min(left, right) - 1e-15 <= float(g[0]) <= max(left, right) + 1e-15
    np.testing.assert_allclose(g[1], 0.0, atol=0)  # h' does not depend on h while v = 0


def test_bouc_wen_check_grads_away_from_kinks():
    P = parameter_set(1)
    h = jnp.array([1.3, -0.7, 0.4])
    v = jnp.array([2.0, -5.0, -1.1])
    f = jax.jit(lambda h, v, A, B, G: bouc_wen_rate(h, v, A, B, G))
    check_grads(f, (h, v, P.A, P.B, P.Gamma), order=1, modes=("fwd", "rev"), eps=1e-5)


# --- clip ------------------------------------------------------------------------------------


@pytest.mark.parametrize("x, slope", [(100.0, None), (-100.0, None), (50.0, 1.0), (150.0, 0.0)])
def test_clip_gradient_finite_at_corners(x, slope):
    g = _all_grads_finite(lambda x: clip(x, 100.0), x)
    # at the corner JAX's clip returns the mean of the one-sided slopes (0.5): a subgradient
    assert 0.0 <= g[0] <= 1.0
    if slope is not None:
        assert g[0] == slope
    assert float(clip(x, 100.0)) == float(np.clip(x, -100.0, 100.0))


# --- barrier ratio ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "e", [0.65, -0.65, 0.65 * (1 + 1e-14), 0.65 * (1 - 1e-14), 0.7, -2.0, 1e3, 0.0, 0.3]
)
def test_barrier_ratio_finite_at_and_beyond_barrier(e):
    l = 0.65
    val = barrier_ratio(e, l)
    assert np.isfinite(val)
    g = _all_grads_finite(barrier_ratio, e, l)
    gap = l * l - e * e
    if abs(gap) >= 2 * BARRIER_FLOOR * l * l:  # the formula as written away from the floor
        np.testing.assert_allclose(val, e / gap, rtol=1e-12)
        np.testing.assert_allclose(g[0], (l * l + e * e) / gap**2, rtol=1e-9)
    else:  # at the barrier: the floored value, same sign as e/(gap) with gap -> +-floor
        assert abs(float(val)) == pytest.approx(abs(e) / (BARRIER_FLOOR * l * l), rel=1e-9)


def test_barrier_ratio_check_grads_inside_and_outside():
    # Inside (|e| < l) and outside (|e| > l) the map is smooth; FD step 1e-6 << distance to l.
    e = jnp.array([0.1, -0.5, 0.64, 0.9, -3.0])
    check_grads(jax.jit(barrier_ratio), (e, 0.65), order=1, modes=("fwd", "rev"), eps=1e-6)


# --- sign ------------------------------------------------------------------------------------


@pytest.mark.parametrize("eps", [0.0, 1e-3, 0.5])
@pytest.mark.parametrize("s", [0.0, -1e-4, 2.0])
def test_sign_gradient_finite(s, eps):
    g = _all_grads_finite(sign, s, eps)
    if eps == 0.0:
        assert float(sign(s, eps)) == float(np.sign(s))
        assert g[0] == 0.0 and g[1] == 0.0  # exact sign: zero derivative, no NaN from s/eps
    else:
        # a quotient and tanh (<= 2 ulps) each side
        np.testing.assert_allclose(sign(s, eps), np.tanh(s / eps), rtol=8 * np.finfo(float).eps)
        np.testing.assert_allclose(g[0], (1 - np.tanh(s / eps) ** 2) / eps, rtol=1e-12)


def test_sign_check_grads_smoothed():
    s = jnp.array([-0.3, 0.0, 0.2])
    check_grads(jax.jit(sign), (s, 0.5), order=1, modes=("fwd", "rev"), eps=1e-5)


# --- the whole law through every kink --------------------------------------------------------


def _blf_v(e, k1, k2, h_rate, l=0.65):
    g = ControllerGains.create(k1=k1, k2=k2, l=l)
    c = force_coefficients(parameter_set(1))
    v, _ = control_law(g, c, e=e, f=1.0 + e, u=0.3, h=0.2, h_rate=h_rate, delta=0.1,
                       f_ref_rate=0.5, int_e=0.0)  # fmt: skip
    return v


@pytest.mark.parametrize(
    "e",
    [
        0.0,
        0.65,  # barrier
        -0.65,
        1.5,  # beyond the barrier
        # sigma2 corner: k2 e/(l^2 - e^2) = L2 = 15 -> e = (-k2 + sqrt(k2^2 + 4 L2^2 l^2))/(2 L2)
        (-100.0 + np.sqrt(100.0**2 + 4 * 15.0**2 * 0.65**2)) / (2 * 15.0),
    ],
)
def test_control_law_gradients_finite_at_kinks(e):
    g = _all_grads_finite(_blf_v, e, 120.0, 100.0, 0.0)
    assert all(np.isfinite(x) for x in g)


def test_control_law_check_grads_away_from_kinks():
    # e = 0.2: sigma1 argument k1 e (l^2 - e^2) = 9.18 > L1 (tanh branch), sigma2 argument
    # k2 e/(l^2 - e^2) = 52 > L2: both smooth there; e = 0.01: both linear.
    e = jnp.array([0.2, 0.01, -0.3])
    check_grads(jax.jit(_blf_v), (e, 120.0, 100.0, 0.4), order=1, modes=("fwd", "rev"), eps=1e-6)
