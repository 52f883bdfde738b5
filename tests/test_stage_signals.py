"""The disturbance on the stage grid of consecutive steps (``signals.values_on_steps``, the angle
addition of ``signals.sines_on_steps``, per call or from per-scenario tables as ``sim.run.drive``
uses them) equals the direct ``value(t)`` to rounding, for every scenario family, in float64 and
float32, batched, and in its gradients; a mixed draw's sines and noise harmonics are today's
variates and disturbance (SPEC §4)."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from piezojax.models.signals import Squdel, SumOfSines, values_on_steps
from piezojax.sim.loop import Scenario, stage_inputs, stage_tables
from piezojax.sim.settings import SimSettings
from piezojax.studies.scenarios import (
    MIXED_FAMILIES,
    CompositeDisturbance,
    DisturbanceFamily,
    draw_disturbance,
)

FAMILIES = ("paper", "sines", "pulses", "noise", "mixed")
SETTINGS = {
    "dopri5": SimSettings(t_end=10.0),
    "sampled": SimSettings(t_end=10.0, mode="sampled", Ts=5e-3, method="dopri5"),  # 5 substeps
}


def _draws(kind, dtype, n=4):
    fam = DisturbanceFamily(kind=kind, gain=(0.5, 3.0), pulse_time=(1.0, 8.0))
    keys = jax.random.split(jax.random.PRNGKey(7), n)
    batch = _draw_batch(keys, fam, dtype)
    return [jax.tree.map(lambda a, i=i: a[i], batch) for i in range(n)]


@jax.jit(static_argnames=("fam", "dtype"))
def _draw_batch(keys, fam, dtype):
    return jax.vmap(lambda k: draw_disturbance(k, fam, 10.0, dtype))(keys)


@jax.jit(static_argnames=("S", "settings", "dtype", "tabled"))
def _inputs(d, n0, S, settings, dtype, tabled=False):
    """The loop's stage inputs of steps n0 .. n0 + S - 1 and the direct value at their times;
    ``tabled``: from the scenario's tables (``stage_tables``), as ``drive`` evaluates a block."""
    sc = Scenario.create(Squdel.create(dtype=dtype), d, dtype=dtype)
    tables = stage_tables(sc, S, settings, dtype) if tabled else None
    w = stage_inputs(sc, n0 + jnp.arange(S, dtype=jnp.int32), settings, dtype, tables)
    return w["t"], w["delta"], d.value(w["t"]).astype(dtype)


def _bound(d, t, dtype):
    """The rounding bound of |fast - direct| [mN/s]. The direct form rounds each angle
    omega t + phi (relative eps, so an absolute error eps |theta| in the sine) and sums K terms
    (K eps); the fast form rounds the row angle the same way and multiplies four phasors and
    a sum of 2K products (about 8 + 2K eps): together at most
    eps G sum|c| (2 (1 + max|theta|) + 3K + 8), c the slots' amplitudes and the cos term's.
    The pulses are evaluated at the same t in both: exact."""
    eps = float(jnp.finfo(dtype).eps)
    t_max = float(np.max(np.abs(t)))
    theta = np.concatenate([
        np.abs(np.asarray(d.sine_omega)) * t_max + np.abs(np.asarray(d.sine_phase)),
        np.asarray(d.noise_omega()) * t_max,
    ])  # fmt: skip
    th = max(t_max, float(theta.max()) if theta.size else 0.0)
    c = float(np.sum(np.abs(np.asarray(d.sine_amp))) + abs(float(d.cos_amp))
              + np.sum(np.abs(np.asarray(d.noise_cos)) + np.abs(np.asarray(d.noise_sin))))  # fmt: skip
    K = d.sine_amp.shape[-1] + d.noise_cos.shape[-1] + 1
    return eps * abs(float(d.gain)) * max(c, 1.0) * (2 * (1 + th) + 3 * K + 8)


@pytest.mark.parametrize("dtype", [jnp.float64, pytest.param(jnp.float32, marks=pytest.mark.slow)])
@pytest.mark.parametrize("kind", FAMILIES)
def test_grid_equals_direct(kind, dtype):
    """Blocks as ``drive`` evaluates them (tables; the last block ends at the horizon, its
    rows use every table), and per call (the steps checked to be consecutive: one draw, float64)."""
    direct_only = sum(DisturbanceFamily(kind=kind).slots()[1:]) == 0  # evaluated directly
    if direct_only and dtype == jnp.float32:
        pytest.skip("evaluated directly in either dtype: float64 checks it")
    # the sampled mode's substeps in float64 (its layout does not depend on the dtype)
    for s_name, st in list(SETTINGS.items())[: 1 if direct_only or dtype != jnp.float64 else None]:
        last = st.n_steps - 100 if s_name != "sampled" else st.n_steps - 40
        blocks = [(0, 100), (3700, 100), (last, 100)] if s_name != "sampled" else [(last, 40)]
        for i, d in enumerate(_draws(kind, dtype)):
            for n0, S in blocks:
                per_call = i == 0 and s_name == "dopri5" and dtype == jnp.float64
                t, delta, direct = _inputs(d, n0, S, st, dtype, tabled=not per_call)
                assert delta.dtype == dtype and delta.shape == t.shape
                err = float(jnp.max(jnp.abs(delta - direct)))
                assert err <= _bound(d, t, dtype), (s_name, n0, err)


def test_whole_grid_several_rows():
    """The whole horizon at once (many rows of ``GRID_ROW`` steps), as ``simulate`` hoists it."""
    st = SETTINGS["dopri5"]
    sines, _, noise = _draws("mixed", jnp.float64, 3)  # the draws of key 7: sines, paper, noise
    assert np.any(np.asarray(sines.sine_amp) != 0) and np.any(np.asarray(noise.noise_cos) != 0)
    for d in (sines, noise):
        t, delta, direct = _inputs(d, 0, st.n_steps + 1, st, jnp.float64)
        assert float(jnp.max(jnp.abs(delta - direct))) <= _bound(d, t, jnp.float64)


def test_not_consecutive_and_scalar_steps_are_direct():
    """Steps that are not consecutive, and a single step, take the direct form (bit-equal)."""
    st = SETTINGS["dopri5"]
    d = _draws("mixed", jnp.float64, 1)[0]

    @jax.jit
    def both(n):
        w = stage_inputs(Scenario.create(Squdel.create(), d), n, st, jnp.float64)
        return w["delta"], d.value(w["t"])

    for n in (jnp.arange(0, 200, 2, dtype=jnp.int32), jnp.asarray(1234, jnp.int32)):
        delta, direct = both(n)
        np.testing.assert_array_equal(np.asarray(delta), np.asarray(direct))


def test_sum_of_sines_on_steps():
    st = SETTINGS["dopri5"]
    s = SumOfSines.create([0.5, 1.5, 2.0], [0.3, 7.0, 19.0], [0.1, 2.0, 5.0], offset=0.25)
    offsets = np.asarray([[0, 0.2, 0.3, 0.8, 8 / 9, 1.0]])  # dopri5's c, one substep

    @jax.jit
    def both(s):
        ns = jnp.arange(500, 600)
        t = stage_inputs(Scenario.create(Squdel.create(), s), ns, st, jnp.float64)["t"]
        return t, values_on_steps(s, t, ns, st.dt, offsets)

    t, fast = both(s)
    # the bound of _bound with sum|a| = 4, max|theta| = 19 * 0.6 + 5, K = 3
    eps = float(jnp.finfo(jnp.float64).eps)
    assert float(jnp.max(jnp.abs(fast - s.value(t)))) <= eps * 4 * (2 * (1 + 16.4) + 17)


def test_vmap_equals_loop():
    st = SETTINGS["dopri5"]
    ds = _draws("mixed", jnp.float64, 6)
    batch = jax.tree.map(lambda *a: jnp.stack(a), *ds)
    ns = jnp.arange(2000, 2100, dtype=jnp.int32)
    ref = Squdel.create()

    def delta(d):
        return stage_inputs(Scenario.create(ref, d), ns, st, jnp.float64)["delta"]

    batched = jax.jit(jax.vmap(delta))(batch)
    for i, d in enumerate(ds):
        # both are the fast form; each within the rounding bound of the direct value
        t, one, _ = _inputs(d, 2000, 100, st, jnp.float64)
        assert float(jnp.max(jnp.abs(batched[i] - one))) <= 2 * _bound(d, t, jnp.float64)


def test_gradients_equal_direct():
    """d/d(parameters) of a weighted sum of the block's values: the fast form's against the
    direct form's. Each derivative is a sum like the value with a factor t (d/d omega) or 1,
    so the value's bound times (1 + max t) bounds it, per unit weight (|weights| <= 1)."""
    st = SETTINGS["dopri5"]
    ns = jnp.arange(5000, 5100, dtype=jnp.int32)
    ref = Squdel.create()
    wts = jnp.cos(jnp.arange(100 * 6, dtype=jnp.float64)).reshape(100, 1, 6)

    @jax.jit
    def grads(d):
        def fast(dd):  # from the tables, made of the parameters (as drive makes them)
            sc = Scenario.create(ref, dd)
            tables = stage_tables(sc, 100, st, jnp.float64)
            return jnp.sum(wts * stage_inputs(sc, ns, st, jnp.float64, tables)["delta"])

        def direct(dd):
            t = stage_inputs(Scenario.create(ref, dd), ns, st, jnp.float64)["t"]
            return jnp.sum(wts * dd.value(t))

        return jax.grad(fast)(d), jax.grad(direct)(d)

    for d in _draws("mixed", jnp.float64, 3)[::2]:  # sines, noise
        t = _inputs(d, 5000, 100, st, jnp.float64)[0]
        gf, gd = grads(d)
        tol = wts.size * _bound(d, t, jnp.float64) * (1 + float(jnp.max(t)))
        for name in ("gain", "cos_amp", "offset", "sine_amp", "sine_omega", "sine_phase",
                     "noise_cos", "noise_sin"):  # fmt: skip
            if getattr(gf, name).size == 0:  # no such slots (the sines family's noise)
                continue
            err = float(jnp.max(jnp.abs(getattr(gf, name) - getattr(gd, name))))
            assert err <= tol, (name, err, tol)


def test_paper_disturbance_unchanged_on_grid():
    """The letter's disturbance (``CompositeDisturbance.paper``, no sine slots) is evaluated
    directly, bit-equal to ``value(t)``, and has no tables."""
    st = SETTINGS["dopri5"]
    d = CompositeDisturbance.paper(1.0, dtype=jnp.float64)
    assert stage_tables(Scenario.create(Squdel.create(), d), 100, st, jnp.float64) is None
    for tabled in (False, True):
        t, delta, direct = _inputs(d, 5400, 200, st, jnp.float64, tabled=tabled)
        np.testing.assert_array_equal(np.asarray(delta), np.asarray(direct))


def _todays_layout(key, fam, dtype):
    """A mixed draw as it was laid out before the noise had fields of its own: one pool of
    max(n_sines, n_noise) sine slots holding the family's sines or its noise harmonics as
    amplitude sqrt(x² + y²) and phase atan2(x, y), from the variates as ``draw_disturbance``
    draws them (the same keys, calls and order)."""
    n_p, n_sin, n_noi = fam.n_pulses, fam.n_sines, fam.n_noise
    n_s = max(n_sin, n_noi)
    k_u, k_n = jax.random.split(key)
    u = jax.random.uniform(k_u, (4 + 4 * n_p + 3 * n_sin,), dtype)
    s0 = 4 + 4 * n_p
    lo, hi = fam.sine_amplitude
    sa = lo + u[s0 : s0 + n_sin] * (hi - lo)
    lo, hi = (math.log(x) for x in fam.sine_omega)
    so = jnp.exp(lo + u[s0 + n_sin : s0 + 2 * n_sin] * (hi - lo))
    sp = u[s0 + 2 * n_sin : s0 + 3 * n_sin] * (2 * math.pi)
    xy = jax.random.normal(k_n, (2, n_noi), dtype) * (fam.noise_std / math.sqrt(n_noi))
    cum = np.cumsum(fam.weights) / np.sum(fam.weights)
    which = jnp.sum(u[3] >= jnp.asarray(cum[:-1], dtype))
    is_sines, is_noise = which == MIXED_FAMILIES.index("sines"), which == 3
    pad = lambda x: jnp.concatenate([x, jnp.zeros(n_s - x.shape[0], dtype)])  # noqa: E731
    pool = lambda s, n: jnp.where(is_noise, pad(n), pad(s))  # noqa: E731
    na, nph = jnp.sqrt(xy[0] ** 2 + xy[1] ** 2), jnp.arctan2(xy[0], xy[1])
    no = jnp.arange(1, n_noi + 1, dtype=dtype) * (fam.noise_cutoff / n_noi)
    amp = jnp.where(is_sines | is_noise, pool(sa, na), 0.0)
    return amp, pool(so, no), pool(sp, nph)


def test_mixed_draw_equals_todays_pool(sizes=(8, 32)):
    """A mixed draw keeps its sines in the sine slots and its noise as cos/sin coefficients
    at the static harmonics: from the same variates, the same disturbance as the former pool
    of max(n_sines, n_noise) amplitude/phase slots to rounding (x cos + y sin against
    R sin(θ + φ), R = sqrt(x² + y²), φ = atan2(x, y): R and φ round to a few eps, the former
    angle θ + φ to eps |θ + φ| <= eps (θ_max + π), θ_max = cutoff t_end, per unit R; the sums'
    order and zero terms at most K eps sum|a|, K the slots, and the other terms' few eps); 60
    draws, every family among them."""
    n_sin, n_noi = sizes
    fam = DisturbanceFamily(kind="mixed", n_sines=n_sin, n_noise=n_noi, gain=(0.5, 3.0))
    keys = jax.random.split(jax.random.PRNGKey(3), 60)
    assert fam.slots() == (fam.n_pulses, n_sin, n_noi)
    t = jnp.linspace(0.0, 10.0, 201)
    z = jnp.zeros(0, jnp.float64)

    @jax.jit
    @jax.vmap
    def both(key):
        d = draw_disturbance(key, fam, 10.0, jnp.float64)
        a, om, ph = _todays_layout(key, fam, jnp.float64)
        old = dataclasses.replace(d, sine_amp=a, sine_omega=om, sine_phase=ph, noise_cos=z,
                                  noise_sin=z)  # fmt: skip
        return d.value(t), old.value(t), a, d

    values, ref, a, new = both(keys)
    assert new.sine_amp.shape == (60, n_sin) and new.noise_cos.shape == (60, n_noi)
    values, ref, a = (np.asarray(x) for x in (values, ref, a))
    eps = float(jnp.finfo(jnp.float64).eps)
    gain = np.abs(np.asarray(new.gain))
    theta_max = fam.noise_cutoff * 10.0
    tol = eps * gain * (np.sum(np.abs(a), -1) + 4.0) * (n_sin + n_noi + 12 + theta_max)
    assert np.all(np.abs(values - ref) <= tol[:, None])
    seen = {"sines" if np.any(np.asarray(s) != 0) else "noise" if np.any(np.asarray(c) != 0)
            else "other" for s, c in zip(new.sine_amp, new.noise_cos, strict=True)}  # fmt: skip
    assert seen == {"sines", "noise", "other"}


def test_noise_tables_are_shared_by_a_batch():
    """The noise harmonics' frequencies are static: under ``vmap`` their tables are one
    unbatched array (the batch's product is one matrix product), the sines' are per scenario."""
    fam = DisturbanceFamily(kind="mixed")
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    batch = _draw_batch(keys, fam, jnp.float64)
    st = SETTINGS["dopri5"]
    sc = lambda d: Scenario.create(Squdel.create(), d)  # noqa: E731
    tabs = lambda i: jax.vmap(lambda d: stage_tables(sc(d), 100, st, jnp.float64)[i],  # noqa: E731
                              out_axes=None)  # fmt: skip
    with pytest.raises(ValueError):  # the sines' tables depend on the batch
        jax.eval_shape(tabs(0), batch)
    assert jax.eval_shape(tabs(1), batch).d.shape == (100 + 1, 2 * fam.n_noise)
