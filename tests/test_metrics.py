"""``trajectory_metrics``: its one-pass reduction against NumPy, under vmap and differentiated."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from piezojax import trajectory_metrics
from piezojax.sim.run import Trajectory


def _trajectory(seed=0, n=401, t_end=2.0, with_extra=True):
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, t_end, n)
    sig = dict(
        t=t,
        e=0.4 * np.sin(7 * t) + 0.05 * rng.standard_normal(n),
        u=3 * np.cos(3 * t) + rng.standard_normal(n),
    )
    if with_extra:
        sig.update(u_dot=rng.standard_normal(n), delta_hat=5 * rng.standard_normal(n))
    return {k: jnp.asarray(v) for k, v in sig.items()}


def _numpy_metrics(s, l, after, u_limit):
    t, e, u = (np.asarray(s[k]) for k in ("t", "e", "u"))
    ae = np.abs(e)
    viol = ae >= l
    late = t >= after - 1e-9
    out = dict(
        iae=np.trapezoid(ae, t), ise=np.trapezoid(e**2, t), max_abs_e=ae.max(),
        max_abs_e_after_1s=ae[late].max() if late.any() else np.nan, u_min=u.min(),
        u_max=u.max(), barrier_held=not viol.any(),
        first_violation_time=t[np.argmax(viol)] if viol.any() else np.inf,
        voltage_excess=0.0 if u_limit is None
        else np.trapezoid(np.maximum(np.abs(u) - u_limit, 0) ** 2, t),
    )  # fmt: skip
    if "u_dot" in s:
        v = np.asarray(s["u_dot"])
        out.update(max_abs_u_dot=np.abs(v).max(), ise_u_dot=np.trapezoid(v**2, t),
                   peak_delta_hat=np.abs(np.asarray(s["delta_hat"])).max())  # fmt: skip
    return out


@pytest.mark.parametrize("l, after, u_limit", [(0.65, 1.0, None), (0.3, 0.5, 2.0), (1.0, 5.0, 0.0)])
@pytest.mark.parametrize("with_extra", [True, False])
def test_metrics_equal_numpy(l, after, u_limit, with_extra):
    s = _trajectory(with_extra=with_extra)
    m = trajectory_metrics(Trajectory(s, jnp.asarray(-1)), l, after=after, u_limit=u_limit)
    want = _numpy_metrics(s, l, after, u_limit)
    assert set(want) | {"finite"} == set(m)
    for k, w in want.items():  # sums of n >= 0 terms: (n + 3) ulps each side; max, min exact
        rtol = 2 * (s["t"].size + 3) * np.finfo(float).eps
        np.testing.assert_allclose(float(m[k]), float(w), rtol=rtol, atol=0, err_msg=k)
    assert bool(m["finite"])
    assert bool(m["barrier_held"]) == (l > 0.6)  # |e| peaks near 0.55


def test_metrics_under_vmap_equal_a_loop_and_record_divergence():
    sigs = [_trajectory(seed) for seed in range(3)]
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *sigs)
    bad = jnp.asarray([-1, 7, -1])
    got = jax.vmap(lambda s, b: trajectory_metrics(Trajectory(s, b), 0.3, u_limit=2.0))(
        stacked, bad
    )
    for i, s in enumerate(sigs):
        want = trajectory_metrics(Trajectory(s, bad[i]), 0.3, u_limit=2.0)
        for k in want:  # a batched reduction may sum in another order: 2 (n + 3) ulps, as above
            rtol = 2 * (s["t"].size + 3) * np.finfo(float).eps
            np.testing.assert_allclose(np.asarray(got[k])[i], np.asarray(want[k]), rtol=rtol,
                                       atol=0, err_msg=k)  # fmt: skip
    np.testing.assert_array_equal(np.asarray(got["finite"]), [True, False, True])


def _plain(s, l, u_limit):
    """The metrics written the obvious way (a reduction each), to differentiate against."""
    t, e, u = s["t"], s["e"], s["u"]

    def trap(y):
        return jnp.sum(0.5 * (y[1:] + y[:-1]) * jnp.diff(t))

    return dict(
        iae=trap(jnp.abs(e)), ise=trap(e * e), max_abs_e=jnp.max(jnp.abs(e)),
        max_abs_e_after_1s=jnp.max(jnp.where(t >= 1.0 - 1e-9, jnp.abs(e), 0.0)),
        u_min=jnp.min(u), u_max=jnp.max(u), ise_u_dot=trap(s["u_dot"] ** 2),
        voltage_excess=trap(jnp.maximum(jnp.abs(u) - u_limit, 0.0) ** 2),
        peak_delta_hat=jnp.max(jnp.abs(s["delta_hat"])),
    )  # fmt: skip


@pytest.mark.parametrize("mode", ["grad", pytest.param("jacfwd", marks=pytest.mark.slow)])
def test_metric_derivatives_equal_the_plain_reductions(mode):
    s = _trajectory()
    keys = list(_plain(s, 0.3, 2.0))

    def fused(z, l, u_limit):
        m = trajectory_metrics(Trajectory(dict(s, **z), jnp.asarray(-1)), l, u_limit=u_limit)
        return jnp.stack([m[k] for k in keys])

    def plain(z, l, u_limit):
        m = _plain(dict(s, **z), l, u_limit)
        return jnp.stack([m[k] for k in keys])

    z = {k: s[k] for k in ("t", "e", "u", "u_dot", "delta_hat")}
    jac = jax.jacrev if mode == "grad" else jax.jacfwd
    got = jac(fused, argnums=(0, 2))(z, 0.3, 2.0)
    want = jac(plain, argnums=(0, 2))(z, 0.3, 2.0)
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        # each entry a few operations on terms up to the largest entry (cancellation where e
        # crosses 0), or (d/du_limit) a sum of n terms of one sign: 2 (n + 3) ulps of that
        w = np.asarray(w)
        tol = 2 * (s["t"].size + 3) * np.finfo(float).eps
        np.testing.assert_allclose(np.asarray(g), w, rtol=tol, atol=tol * np.max(np.abs(w)))
    assert np.any(np.asarray(got[0]["e"]) != 0) and np.any(np.asarray(got[1]) != 0)


def test_metrics_of_a_batch_without_vmap_is_an_error():
    s = jax.tree.map(lambda a: jnp.stack([a, a]), _trajectory())
    with pytest.raises(ValueError, match="one trajectory"):
        trajectory_metrics(Trajectory(s, jnp.asarray([-1, -1])), 0.65)
