"""The worst-case disturbance search: the spline and its exact bounds, gradient ascent raises the
objective through the closed loop, bisection brackets a threshold, and ``piezojax attack`` writes
its files. Short horizons and Euler keep compiles small."""

import contextlib
import io
import json
import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from piezojax import cli
from piezojax.studies.attack import (
    AttackSpec,
    KnotDisturbance,
    bisect,
    gradient_attack,
    n_knots,
    project,
    random_raw,
    random_search,
    without_attacker,
)

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.toml"


def short_text(extra: str = "") -> str:
    text = PAPER.read_text()
    for old, new in (("t_end = 10.0", "t_end = 0.4"), ('method = "dopri5"', 'method = "euler"')):
        text = text.replace(old, new)
    return text + extra


def test_knot_spline_values_rates_and_exact_bounds():
    c = jnp.asarray([0.0, 1.0, -2.0, 0.5])
    d = KnotDisturbance(c, jnp.asarray(0.5))
    t = jnp.asarray([0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0])
    np.testing.assert_allclose(d.value(t), [0, 0.5, 1, -0.5, -2, -0.75, 0.5, 0.5])
    np.testing.assert_allclose(d.rate(jnp.asarray([0.1, 0.6, 1.1])), [2.0, -6.0, 5.0])
    raw = random_raw(jax.random.PRNGKey(0), 101, 0.05)
    for D, R in ((3.0, 30.0), (3.0, 1.0), (0.1, 1e6)):
        k = project(raw, D, R, 0.05)
        m, r = float(jnp.max(jnp.abs(k))), float(jnp.max(jnp.abs(jnp.diff(k)))) / 0.05
        assert m <= D * (1 + 1e-12) and r <= R * (1 + 1e-12)
        assert math.isclose(m, D, rel_tol=1e-12) or math.isclose(r, R, rel_tol=1e-12)
        # and the spline between knots never exceeds them (piecewise linear)
        tt = jnp.linspace(0, 5.0, 5001)
        assert float(jnp.max(jnp.abs(KnotDisturbance(k, jnp.asarray(0.05)).value(tt)))) <= m
    assert n_knots(5.0, 0.05) == 101 and n_knots(5.01, 0.05) == 102
    # the degenerate rays: zero stays zero (it was NaN), a constant meets the amplitude bound,
    # and both have finite gradients
    zero, const = jnp.zeros(5), jnp.full(5, -0.25)
    np.testing.assert_array_equal(project(zero, 3.0, 30.0, 0.05), np.zeros(5))
    np.testing.assert_allclose(project(const, 3.0, 30.0, 0.05), np.full(5, -3.0), rtol=1e-15)
    for ray in (zero, const):
        g = jax.grad(lambda x: jnp.sum(project(x, 3.0, 30.0, 0.05) ** 2))(ray)
        assert np.all(np.isfinite(np.asarray(g)))


def test_bisection_brackets_a_monotone_threshold():
    spec = AttackSpec(bound=1.0, bisection_steps=8)
    calls = []

    def search(b):
        calls.append(b)
        return dict(broken=b >= 3.3, bound=b, best_ratio=b / 3.3, simulations=1)

    r = bisect(search, spec)
    assert r["held_below"] < 3.3 <= r["threshold"]
    assert r["threshold"] - r["held_below"] <= 4.0 / 2**8 + 1e-12
    assert calls[:3] == [1.0, 2.0, 4.0]
    never = bisect(lambda b: dict(broken=False, bound=b), AttackSpec(bound=1.0, max_doublings=2))
    assert never["threshold"] == math.inf and never["held_below"] == 4.0


@pytest.fixture(scope="module")
def loop():
    import tomllib

    from piezojax.config.simulation import parse_config

    cfg = parse_config(tomllib.loads(short_text()))
    return cfg.params, cfg.scenario, cfg.settings


#: The search of both tests below (the CLI's from ``ATTACK``): one set of compiled programs.
ATTACK = dict(starts=4, iterations=4, spacing=0.02, learning_rate=0.5, soft_after=0.05,
              bound=20.0, bisection_steps=2, max_doublings=2)  # fmt: skip


@pytest.mark.slow
def test_gradient_ascent_raises_the_objective_and_counts_simulations(loop):
    params, scenario, settings = loop
    spec = AttackSpec(**ATTACK)
    r = gradient_attack(params, scenario, settings, spec, 3.0, stop_when_broken=False)
    assert r["simulations"] == 16 and len(r["objective"]) == 4
    assert r["objective"][-1] > r["objective"][0]  # ascent works through the closed loop
    assert all(np.diff(r["history"]) >= 0)  # best-so-far
    k = r["best_knots"]
    assert np.max(np.abs(k)) <= 3.0 * (1 + 1e-12)
    assert np.max(np.abs(np.diff(k))) / 0.02 <= 30.0 * (1 + 1e-12)
    # a huge bound breaks the barrier (also for random search), a tiny one does not; the
    # budget of the CLI's comparison, starts x iterations
    big = random_search(params, scenario, settings, spec, 200.0, 16)
    small = random_search(params, scenario, settings, spec, 1e-3, 16)
    assert big["broken"] and not small["broken"] and big["simulations"] == 16


def run_cli(*argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


@pytest.mark.slow
def test_cli_attack_writes_its_files(tmp_path, loop):
    extra = "\n[attack]\n" + "".join(f"{k} = {v}\n" for k, v in ATTACK.items())
    config = tmp_path / "attack.toml"
    config.write_text(short_text(extra))
    rc, stdout, stderr = run_cli("attack", config, "--out", tmp_path / "out")
    assert rc == 0, stderr
    assert "smallest bound that breaks" in stdout
    s = json.loads((tmp_path / "out" / "attack.json").read_text())
    assert s["attack"]["simulations"] <= 16 * len(s["attack"]["history"])
    assert s["random_search"] is not None and s["run"]["random_budget_per_bound"] == 16
    for name in ("worst_disturbance.csv", "worst.png", "bisection.png", "config.toml"):
        assert (tmp_path / "out" / name).stat().st_size > 0
    bad = tmp_path / "bad.toml"
    bad.write_text(short_text("\n[attack]\nstarts = 0\n"))
    rc, _, stderr = run_cli("attack", bad, "--out", tmp_path / "o2")
    assert rc == 2 and "attack.starts" in stderr


def test_a_loop_that_breaks_with_no_attacker_has_threshold_zero_and_no_search(tmp_path, loop):
    # The bisection's lower end D = 0 is the undisturbed loop. With the attacker on top of a
    # configured disturbance 30x the letter's, that loop leaves |e| < l by itself: there is no
    # smallest breaking bound > 0 to search for, and saying "the smallest bound found" would be
    # false. Without on_top (the attacker replaces it) the same loop holds: e(0)/l = 0.5/0.65.
    params, scenario, settings = loop
    held = without_attacker(params, scenario, settings, AttackSpec(spacing=0.02))
    assert not held["broken"] and held["ratio"] == pytest.approx(0.5 / 0.65, rel=1e-12)
    assert held["first_violation_time"] == math.inf
    extra = "\n[attack]\n" + "".join(f"{k} = {v}\n" for k, v in ATTACK.items()) + "on_top = true\n"
    config = tmp_path / "attack.toml"
    config.write_text(short_text(extra).replace("gain = 1.0", "gain = 30.0"))
    rc, stdout, stderr = run_cli("attack", config, "--out", tmp_path / "out")
    assert rc == 0, stderr
    assert "leaves |e| < l with no attacker" in stdout and "no search run" in stdout, stdout
    s = json.loads((tmp_path / "out" / "attack.json").read_text())
    assert s["without_attacker"]["broken"] and s["without_attacker"]["max_abs_e_over_l"] > 1.0
    assert 0.0 < s["without_attacker"]["first_violation_time"] < 0.4
    assert s["attack"]["threshold"] == 0.0 and s["attack"]["history"] == []
    assert s["random_search"]["threshold"] == 0.0 and s["worst"]["bound"] == 0.0
    assert s["worst"]["best_ratio"] == s["without_attacker"]["max_abs_e_over_l"]
    assert not (tmp_path / "out" / "bisection.png").exists()  # no search, nothing to plot
    for name in ("worst_disturbance.csv", "worst.png", "config.toml"):
        assert (tmp_path / "out" / name).stat().st_size > 0


def test_spacing_past_the_horizon_and_starts_that_cannot_fit_are_refused(loop):
    import tomllib

    from piezojax.config.attack import parse_attack_config
    from piezojax.config.common import ConfigError
    from piezojax.studies.attack import check_attack

    def refused(extra):
        with pytest.raises(ConfigError) as err:
            parse_attack_config(tomllib.loads(short_text("\n[attack]\n" + extra)))
        return str(err.value)

    # t_end = 0.4 s: knots 0.5 s apart would have the second past the horizon
    msg = refused("spacing = 0.5\n")
    assert msg.startswith("'attack.spacing' = 0.5 s is longer than simulation.t_end = 0.4 s"), msg
    parse_attack_config(tomllib.loads(short_text("\n[attack]\nspacing = 0.4\n")))  # = t_end: ok
    msg = refused("starts = 1000000000000\n")
    assert msg.startswith("'attack.starts' = 1000000000000") and "of memory" in msg, msg
    # the API refuses the same before drawing a start
    _, _, settings = loop
    with pytest.raises(ValueError, match="'attack.spacing'"):
        check_attack(AttackSpec(spacing=1.0), settings)
    # one wording for every count: bisection_steps may be 0, starts may not
    assert "attack.bisection_steps must be an integer >= 0, got -1" in refused(
        "bisection_steps = -1\n"
    )
    assert "attack.starts must be an integer >= 1, got 0" in refused("starts = 0\n")
