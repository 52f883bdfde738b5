"""Scenario families: the letter's disturbance is reproduced exactly, draws respect their ranges
and are reproducible from (seed, index) alone, batches are vmap-able pytrees, and configuration
tables are validated with clear errors. No closed loop here (fast)."""

import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from piezojax.config.common import ConfigError
from piezojax.config.scenarios import distribution_from_table
from piezojax.config.simulation import load_config
from piezojax.models.params import PHYSICAL_NAMES, TABLE_I
from piezojax.models.signals import PaperDisturbance
from piezojax.studies.scenarios import (
    CompositeDisturbance,
    DisturbanceFamily,
    PlantUncertainty,
    ScenarioDistribution,
    draw,
    draw_batch,
    index_draw,
    measurement_noise,
    noise_sequence,
    scenario_key,
)

PAPER = pathlib.Path(__file__).resolve().parents[1] / "configs" / "paper.toml"
EPS = np.finfo(np.float64).eps


@pytest.fixture(scope="module")
def base():
    cfg = load_config(PAPER)
    return cfg.params, cfg.scenario


def test_composite_paper_equals_the_letters_disturbance():
    t = jnp.linspace(0.0, 10.0, 20001)
    for G in (1.0, 3.0):
        a = CompositeDisturbance.paper(G).value(t)
        b = PaperDisturbance.create(G).value(t)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        # -2 G sin t, its two roundings ordered otherwise: <= 2 ulps of 2 G
        np.testing.assert_allclose(CompositeDisturbance.paper(G).rate(t),
                                   PaperDisturbance.create(G).rate(t), rtol=0,
                                   atol=2 * EPS * 2 * G)  # fmt: skip


@pytest.mark.parametrize("kind", ["mixed"])
def test_draw_is_reproducible_and_batch_equals_loop(base, kind):
    params, scenario = base
    dist = ScenarioDistribution(DisturbanceFamily(kind), PlantUncertainty(0.2), 0.01, 0.5)
    batch = draw_batch(7, jnp.arange(5), dist, params, scenario, 10.0)
    t = jnp.linspace(0.0, 10.0, 101)
    draw_one = jax.jit(draw, static_argnames=("dist", "t_end"))
    for i in range(5):
        one = draw_one(scenario_key(7, i), dist, params, scenario, 10.0)
        # the same random bits, batched or not: a draw is a few elementwise operations on them
        # (a + (b - a) u, a normal's inverse erf) that XLA may contract into FMAs in one
        # program and not the other: <= 1 ulp each, 8 ulps; the disturbance's cos on top
        for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(index_draw(batch, i)), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=8 * EPS, atol=0)
        a = np.asarray(one.scenario.disturbance.value(t))
        b = np.asarray(index_draw(batch, i).scenario.disturbance.value(t))
        np.testing.assert_allclose(a, b, rtol=0, atol=16 * EPS * np.max(np.abs(b)))
    other = draw_batch(8, jnp.arange(5), dist, params, scenario, 10.0)
    assert not np.allclose(other.params.plant.k_ob, batch.params.plant.k_ob)


def test_paper_family_ranges(base):
    params, scenario = base
    fam = DisturbanceFamily("paper", gain=(0.5, 3.0), pulse_time=(2.0, 8.0), pulse_width=(0.2, 1.5))
    d = draw_batch(0, jnp.arange(400), ScenarioDistribution(fam), params, scenario, 10.0)
    dist = d.scenario.disturbance
    g = np.asarray(dist.gain)
    assert g.min() >= 0.5 and g.max() <= 3.0 and g.max() - g.min() > 2.0
    s0, w = np.asarray(dist.pulse_start[:, 0]), np.asarray(dist.pulse_width[:, 0])
    assert s0.min() >= 2.0 and s0.max() <= 8.0
    assert w.min() >= 0.2 and w.max() <= 1.5
    np.testing.assert_allclose(dist.pulse_start[:, 1], s0 + w, rtol=EPS)  # one addition each
    # each drawn signal is G [2 cos t + 1 + 2 Pi - 2 Pi] with its own timing
    i = 3
    t = jnp.linspace(0, 10, 1001)
    one = index_draw(d, i).scenario.disturbance
    ref = g[i] * (2 * np.cos(t) + 1 + 2 * ((t >= s0[i]) & (t < s0[i] + w[i]))
                  - 2 * ((t >= s0[i] + w[i]) & (t < s0[i] + 2 * w[i])))  # fmt: skip
    # terms up to 5 G: XLA's and NumPy's cos (<= 2 ulps each), <= 4 roundings each side
    np.testing.assert_allclose(one.value(t), ref, rtol=0, atol=16 * EPS * 5 * g[i])


@pytest.fixture(scope="module")
def mixed(base):
    """400 draws of one distribution that exercises plant, initial error and family mixing."""
    params, scenario = base
    fam = DisturbanceFamily("mixed", weights=(1.0, 1.0, 2.0, 0.0))
    dist = ScenarioDistribution(fam, PlantUncertainty(0.3), noise_std=0.05, initial_error=0.8)
    return draw_batch(1, jnp.arange(400), dist, params, scenario, 10.0)


def test_plant_uncertainty(base, mixed):
    params, _ = base
    for n in PHYSICAL_NAMES:
        r = np.asarray(getattr(mixed.params.plant, n)) / float(getattr(params.plant, n))
        assert r.min() >= 0.7 - 1e-12 and r.max() <= 1.3 + 1e-12, n
        assert r.min() < 0.75 and r.max() > 1.25, n  # the whole range is used
        # the model that observer and controller assume stays nominal (SPEC §1)
        np.testing.assert_array_equal(getattr(mixed.params.model, n), getattr(params.model, n))


def test_plant_sets(base):
    params, scenario = base
    sets = ScenarioDistribution(plant=PlantUncertainty(0.0, sets=(2, 3), model_follows_set=True))
    d = draw_batch(2, jnp.arange(50), sets, params, scenario, 10.0)
    A = np.asarray(d.params.plant.A)
    assert set(np.round(A, 6)) == {TABLE_I[2]["A"], TABLE_I[3]["A"]}
    np.testing.assert_array_equal(d.params.model.A, d.params.plant.A)


def test_initial_error_inside_the_barrier(base, mixed):
    params, scenario = base
    e0 = np.asarray(mixed.scenario.f0) - float(scenario.reference.value(0.0))
    l = float(params.controller.l)
    assert np.all(np.abs(e0) <= 0.8 * l) and np.abs(e0).max() > 0.7 * l


def test_initial_error_range(base):
    params, scenario = base
    dist = ScenarioDistribution(initial_error=(-0.9, -0.3))
    assert dist.max_initial_error() == 0.9 and ScenarioDistribution().max_initial_error() is None
    d = draw_batch(5, jnp.arange(200), dist, params, scenario, 10.0)
    r = (np.asarray(d.scenario.f0) - float(scenario.reference.value(0.0))) / float(
        params.controller.l
    )
    assert np.all((r >= -0.9) & (r <= -0.3)) and r.min() < -0.85 and r.max() > -0.35
    # the one-number form is the symmetric pair
    sym = ScenarioDistribution(initial_error=0.5)
    assert sym.initial_error == (-0.5, 0.5)
    for bad in ((-1.0, 0.2), (0.3, -0.3), (0.2, 1.0), -0.1):
        with pytest.raises(ValueError, match="initial error"):
            ScenarioDistribution(initial_error=bad)


def test_mixed_family_uses_each_family_by_weight(mixed):
    dist = mixed.scenario.disturbance
    paper = np.asarray(dist.cos_amp) != 0
    sines = np.any(np.asarray(dist.sine_amp) != 0, axis=1)
    noise = np.any(np.asarray(dist.noise_cos) != 0, axis=1) | np.any(
        np.asarray(dist.noise_sin) != 0, axis=1
    )
    pulses = np.any(np.asarray(dist.pulse_amp[:, 2:]) != 0, axis=1)
    assert not noise.any()  # weight 0
    assert np.all(paper.astype(int) + sines + pulses == 1)  # exactly one family each
    # expected 1/4, 1/4, 1/2; binomial sd 0.022, 0.025
    assert 0.17 < paper.mean() < 0.33 and 0.17 < sines.mean() < 0.33 and 0.4 < pulses.mean() < 0.6


def test_band_limited_noise_has_its_std_and_band(base):
    params, scenario = base
    fam = DisturbanceFamily("noise", noise_std=2.0, noise_cutoff=5.0, n_noise=32)
    d = draw_batch(5, jnp.arange(200), ScenarioDistribution(fam), params, scenario, 10.0)
    dist = d.scenario.disturbance
    assert dist.noise_cos.shape == dist.noise_sin.shape == (200, 32)
    nu = np.asarray(dist.noise_omega())  # the harmonics k 5/32, k = 1..32
    assert nu.shape == (32,) and float(nu.max()) <= 5.0 + 1e-12 and float(nu.min()) > 0
    t = jnp.linspace(0, 10, 501)
    x = np.asarray(jax.jit(jax.vmap(lambda s: s.value(t)))(dist))
    assert abs(x.std() - 2.0) < 0.15  # 200 x 32 Gaussian components: sd of the estimate ~2 %


def test_measurement_noise_is_blockwise_independent(base):
    params, scenario = base
    d = draw(scenario_key(0, 0), ScenarioDistribution(noise_std=0.05), params, scenario, 1.0)
    seq = np.asarray(noise_sequence(d, 2001))
    for n in (0, 17, 2000):
        assert seq[n] == float(measurement_noise(d.noise_key, d.noise_std, n, seq.dtype))
    assert abs(seq.std() - 0.05) < 0.005 and abs(seq.mean()) < 0.005


def test_distributions_are_hashable_static_settings():
    a = ScenarioDistribution(DisturbanceFamily("sines", gain=[1, 2]), PlantUncertainty(0.1))
    b = ScenarioDistribution(DisturbanceFamily("sines", gain=(1.0, 2.0)), PlantUncertainty(0.1))
    assert hash(a) == hash(b) and a == b


def test_distribution_from_table_and_its_errors():
    d = distribution_from_table(dict(noise_std=0.01, initial_error=0.5,
                                     disturbance=dict(family="paper", gain=[0.5, 3.0]),
                                     plant=dict(uncertainty=0.2, sets=[1, 4])))  # fmt: skip
    assert d.disturbance.gain == (0.5, 3.0) and d.plant.sets == (1, 4)
    bad = [
        (dict(foo=1), "scenarios.foo"),
        (dict(disturbance=dict(family="waves")), "family"),
        (dict(disturbance=dict(family="paper", amplitude=2)), "disturbance.amplitude"),
        (dict(plant=dict(uncertainty=1.5)), "uncertainty"),
        (dict(plant=dict(sets=[5])), "sets"),
        (dict(plant=dict(names=["k"])), "unknown plant parameters"),
        (dict(initial_error=1.0), "initial error"),
        (dict(initial_error=[0.5, -0.5]), "initial error"),
        (dict(disturbance=dict(family="paper", gain=[3.0, 1.0])), "low <= high"),
    ]
    for table, needle in bad:
        with pytest.raises(ConfigError, match=needle):
            distribution_from_table(table)
    assert math.isclose(DisturbanceFamily("noise").noise_cutoff, 10.0)
