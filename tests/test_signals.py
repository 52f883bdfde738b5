"""Scenario signals (SPEC §4): ``rate`` is the time derivative of ``value``; the paper's levels."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from piezojax import Constant, PaperDisturbance, SignalSum, Squdel, Step, SumOfSines

EPS = np.finfo(np.float64).eps

# Times away from the disturbance's jumps at 5.5, 6.5, 7.5 s (|t - jump| >= 0.05 s).
T = jnp.concatenate([jnp.linspace(0.0, 5.45, 300), jnp.linspace(5.55, 6.45, 40),
                     jnp.linspace(6.55, 7.45, 40), jnp.linspace(7.55, 12.0, 200)])  # fmt: skip

SMOOTH = {
    "squdel": Squdel.create(),
    "squdel_other": Squdel.create(omega=2.5, kappa=0.3, amplitude=1.7, offset=-0.2),
    "sines": SumOfSines.create([0.5, 0.3, 2.0], [2.0, 5.0, 0.7], [0.1, 0.4, -1.0], offset=1.0),
    "paper": PaperDisturbance.create(1.0),
    "paper_G3": PaperDisturbance.create(3.0),
    "constant": Constant.create(2.5),
    "sum": SignalSum((Squdel.create(), SumOfSines.create([0.5], [3.0]), Constant.create(1.0))),
}


@pytest.mark.parametrize("name", sorted(SMOOTH))
def test_rate_equals_autodiff_derivative_of_value(name):
    sig = SMOOTH[name]
    d_value = jax.vmap(jax.grad(lambda t: sig.value(t)))(T)
    # same function differentiated two ways in float64: agreement to a few ulps of the rate's
    # scale (the squdel rate peaks at amplitude/kappa = 11 mN/s near its fronts)
    scale = max(1.0, float(jnp.max(jnp.abs(d_value))))
    np.testing.assert_allclose(sig.rate(T), d_value, rtol=0, atol=1e-13 * scale)


@pytest.mark.parametrize("name", ["squdel", "sines", "paper"])
def test_rate_equals_central_difference_of_value(name):
    sig = SMOOTH[name]
    h = 1e-5  # truncation h^2 |f'''|/6 ~ 1e-10 * 1/kappa^3 / 6 ~ 2e-8; roundoff eps/h ~ 2e-11
    fd = (sig.value(T + h) - sig.value(T - h)) / (2 * h)
    np.testing.assert_allclose(sig.rate(T), fd, rtol=0, atol=1e-6)


def test_squdel_values():
    r = Squdel.create()
    assert float(r.value(0.0)) == 2.0  # f^d(0) = 2 (SPEC §4)
    # terms of size 1: sin, cos (<= 2 ulps) and ~4 roundings: 8 ulps of 1
    np.testing.assert_allclose(r.value(np.pi), 0.0, atol=8 * EPS)
    np.testing.assert_allclose(r.value(np.pi / 2), 1.0, atol=8 * EPS)
    assert float(r.rate(0.0)) == 0.0
    # plateau at 2 and 0 as kappa -> 0: at t = 1 (away from the fronts at pi/2) within ~kappa^2
    np.testing.assert_allclose(r.value(1.0), 1 + 1 / np.sqrt(1 + (0.09 * np.tan(1.0)) ** 2))
    # the steepest slope, at the fronts t = pi/2 + k pi, is -amplitude/kappa
    np.testing.assert_allclose(r.rate(np.pi / 2), -1 / 0.09, rtol=1e-12)


@pytest.mark.parametrize("G", [1.0, 3.0])
def test_paper_disturbance_levels(G):
    d = PaperDisturbance.create(G)
    base = lambda t: G * (2 * np.cos(t) + 1)  # noqa: E731
    # +2G on [5.5, 6.5), -2G on [6.5, 7.5), nothing elsewhere (the unit rectangle is [-1/2, 1/2))
    cases = [(0.0, 0), (5.4999, 0), (5.5, 2), (6.0, 2), (6.4999, 2), (6.5, -2), (7.0, -2),
             (7.4999, -2), (7.5, 0), (9.0, 0)]  # fmt: skip
    # terms up to 5 G (2 G |cos| + G + 2 G): XLA's and NumPy's cos (<= 2 ulps each) and
    # <= 4 roundings each side: 16 ulps of 5 G
    for t, level in cases:
        np.testing.assert_allclose(d.value(t), base(t) + level * G, rtol=0, atol=16 * EPS * 5 * G,
                                   err_msg=f"t={t}")  # fmt: skip
    # the rate does not feed the jumps forward (sin <= 2 ulps, 2 roundings, each side)
    np.testing.assert_allclose(d.rate(6.5), -2 * G * np.sin(6.5), rtol=8 * EPS)


def test_step_and_constant():
    s = Step.create(time=1.0, initial=0.5, final=2.0)
    np.testing.assert_array_equal(s.value(jnp.array([0.0, 0.999, 1.0, 3.0])), [0.5, 0.5, 2.0, 2.0])
    np.testing.assert_array_equal(s.rate(jnp.array([0.0, 1.0])), [0.0, 0.0])
    c = Constant.create(1.5)
    np.testing.assert_array_equal(c.value(T), np.full(T.shape, 1.5))
    np.testing.assert_array_equal(c.rate(T), np.zeros(T.shape))


def test_sum_of_sines_rejects_unequal_lengths():
    with pytest.raises(ValueError, match="equal length"):
        SumOfSines.create([1.0, 2.0], [1.0])


def test_signals_keep_grid_shape_and_vmap_over_parameters():
    t = jnp.linspace(0.0, 1.0, 12).reshape(3, 4)
    for sig in SMOOTH.values():
        assert sig.value(t).shape == t.shape and sig.rate(t).shape == t.shape
    # a batch of disturbances of one kind is a pytree with a leading axis
    gains = jnp.array([0.5, 1.0, 3.0])
    batch = jax.vmap(PaperDisturbance)(gains)
    vals = jax.vmap(lambda d: d.value(t))(batch)
    for i, G in enumerate(gains):
        # batched or not: vectorised or scalar cos (<= 2 ulps each) of terms up to 3 G
        want = PaperDisturbance.create(G).value(t)
        np.testing.assert_allclose(vals[i], want, rtol=0, atol=8 * EPS * 3 * float(G))


def test_signals_differentiable_in_their_parameters():
    # d/dkappa of the squdel at t = 1 against a central difference (h = 1e-6: error ~1e-10)
    f = lambda k: Squdel.create(kappa=k).value(1.0)  # noqa: E731
    h = 1e-6
    fd = (f(0.09 + h) - f(0.09 - h)) / (2 * h)
    np.testing.assert_allclose(jax.grad(f)(0.09), fd, rtol=1e-7)


def test_float32_signals_stay_float32():
    t = jnp.linspace(0.0, 10.0, 5, dtype=jnp.float32)
    for sig in (Squdel.create(dtype=jnp.float32), PaperDisturbance.create(dtype=jnp.float32),
                SumOfSines.create([1.0], [2.0], dtype=jnp.float32)):  # fmt: skip
        assert sig.value(t).dtype == jnp.float32
        assert sig.rate(t).dtype == jnp.float32
