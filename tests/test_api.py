"""The public API imports, and dtypes are preserved (a float32 configuration simulates in
float32 even with x64 enabled; the library itself never enables float64)."""

import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import piezojax
from piezojax import SIGNAL_NAMES, simulate, trajectory_metrics
from piezojax.config.simulation import load_config, parse_config

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.toml"


@pytest.mark.parametrize("name", piezojax.__all__)
def test_every_public_name_imports(name):
    obj = getattr(piezojax, name)
    assert obj is not None
    exec(f"from piezojax import {name}", {})


def test_all_is_unique_and_complete():
    assert len(set(piezojax.__all__)) == len(piezojax.__all__)
    for name in ("simulate", "SimSettings", "LoopParams", "Scenario", "trajectory_metrics"):
        assert name in piezojax.__all__


def _float32_config(t_end=1.0):
    import tomllib

    raw = tomllib.loads(PAPER.read_text())
    raw["simulation"] = dict(raw["simulation"], dtype="float32", t_end=t_end)
    return parse_config(raw)


def test_float32_config_simulates_in_float32_under_x64():
    assert jax.config.jax_enable_x64  # conftest: the default float would be float64
    c = _float32_config()
    leaves = jax.tree.leaves((c.params, c.scenario))
    assert all(x.dtype == jnp.float32 for x in leaves if jnp.issubdtype(x.dtype, jnp.floating))
    traj = simulate(c.params, c.scenario, c.settings)
    for name in SIGNAL_NAMES:
        assert traj[name].dtype == jnp.float32, name
    m = trajectory_metrics(traj, c.params.controller.l)
    for k, v in m.items():
        if jnp.issubdtype(v.dtype, jnp.floating):
            assert v.dtype == jnp.float32, k
    # and it is the same loop: float32 rounding (6e-8 relative) accumulated over 1000 steps of
    # a stable loop; measured 7e-7 mN on f; bound 1e-5
    c64 = load_config(PAPER)
    traj64 = simulate(c64.params, c64.scenario, c64.settings.replace(t_end=1.0))
    np.testing.assert_allclose(traj["f"], traj64["f"], rtol=0, atol=1e-5)


def test_float64_config_simulates_in_float64():
    c = load_config(PAPER)
    traj = simulate(c.params, c.scenario, c.settings.replace(t_end=0.5))
    assert traj["f"].dtype == jnp.float64 and traj["e"].dtype == jnp.float64


def test_library_does_not_enable_x64():
    """Import the package and simulate in a fresh interpreter: x64 stays off, results float32."""
    code = (
        "import jax, piezojax\n"
        "from piezojax import *\n"
        "assert not jax.config.jax_enable_x64\n"
        "p = LoopParams.create(parameter_set(1))\n"
        "s = Scenario.create(Squdel.create(), PaperDisturbance.create(1.0))\n"
        "t = simulate(p, s, SimSettings(t_end=0.05))\n"
        "assert not jax.config.jax_enable_x64\n"
        "print(t['f'].dtype)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                         timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "float32"
