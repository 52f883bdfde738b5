"""Smoke tests of the figures: they are written, non-empty, and leak no pyplot state (of loops
run with Euler steps, which compile fastest: the figures do not depend on the integrator)."""

import pathlib
import subprocess
import sys
import tempfile

import numpy as np
import pytest

from piezojax import (
    ControllerGains,
    LoopParams,
    PaperDisturbance,
    Scenario,
    SimSettings,
    Squdel,
    parameter_set,
    simulate,
)
from piezojax.plots import simulation as plots

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def short_run():
    """0.3 s of the nominal loop (paper mode) as NumPy arrays."""
    params = LoopParams.create(parameter_set(1))
    scenario = Scenario.create(Squdel.create(), PaperDisturbance.create(1.0))
    traj = simulate(params, scenario, SimSettings(t_end=0.3, dt=1e-3, method="euler"))
    return {k: np.asarray(v) for k, v in traj.signals.items()}


def _is_png(path) -> bool:
    return path.exists() and path.stat().st_size > 1000 and path.read_bytes()[:8] == PNG_MAGIC


def test_plot_simulation_writes_pngs(short_run, tmp_path):
    paths = plots.plot_simulation(short_run, tmp_path / "run", l=0.65, M1=7.1, M2=16.0, title="t")
    names = {p.name for p in paths}
    assert {"force.png", "error.png", "control.png", "hysteresis_loop.png"} <= names
    assert "saturations.png" in names
    assert all(_is_png(p) for p in paths)
    # Atomic writes leave no temporary files behind.
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == sorted(names)


@pytest.mark.slow
def test_plot_simulation_skips_saturations_for_baselines(tmp_path):
    params = LoopParams.create(parameter_set(1), controller=ControllerGains.create("pi_ff"))
    scenario = Scenario.create(Squdel.create(), PaperDisturbance.create(3.0))
    traj = simulate(params, scenario, SimSettings(t_end=0.2, dt=1e-3, method="euler"))
    paths = plots.plot_simulation(traj.signals, tmp_path, l=0.65, M1=7.1, M2=16.0)
    assert "saturations.png" not in {p.name for p in paths}
    assert all(_is_png(p) for p in paths)


def test_comparison_and_panels(short_run, tmp_path):
    runs = {"a": short_run, "b": dict(short_run, e=2 * short_run["e"])}
    p = plots.plot_comparison(runs, tmp_path / "cmp.png", rows=[("f", "force [mN]"),
                              ("int_abs_e", "∫|e| [mN·s]")], reference="f_ref")  # fmt: skip
    assert _is_png(p)
    t = short_run["t"]
    published = {"t_e": t, "y_e": short_run["e"] + 1e-3}
    panel = dict(curves=[(t, short_run["e"], "e", "e", {})], published=published,
                 ylabel="e [mN]", bounds=[(0.65, "±l")], xlim=(0.0, 0.1))  # fmt: skip
    assert _is_png(plots.plot_panels([panel], tmp_path / "panel.png"))


def test_int_abs_e_is_cumulative_trapezoid():
    t = np.linspace(0.0, 1.0, 11)
    s = {"t": t, "e": -np.ones_like(t)}
    np.testing.assert_allclose(plots.derived_signal(s, "int_abs_e"), t, rtol=0, atol=1e-12)


def test_no_pyplot_state():
    # Importing and using the module must not pull in pyplot's global figure registry.
    code = (
        "import sys, numpy as np; from piezojax.plots import simulation as plots; "
        "t = np.linspace(0, 1, 5); plots.plot_hysteresis_loop("
        "{'t': t, 'u': t, 'h': t}, sys.argv[1]); "
        "assert 'matplotlib.pyplot' not in sys.modules"
    )
    with tempfile.TemporaryDirectory() as d:
        out = pathlib.Path(d) / "loop.png"
        subprocess.run([sys.executable, "-c", code, str(out)], check=True)
        assert _is_png(out)
