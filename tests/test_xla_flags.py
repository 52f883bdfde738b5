"""XLA:CPU's small-loop kernels (``piezojax._xla.flags``): parsing, setting, and in effect here;
and the private layer's check of the tested JAX range (``piezojax._xla``)."""

import jax
import jax.numpy as jnp
import pytest

import piezojax as pj
from piezojax import _xla
from piezojax._xla import flags as xla_flags
from piezojax._xla.flags import OPTION, small_loop_threshold, small_loops_active, use_small_loops


@pytest.mark.parametrize("flags, want", [
    ("", None),
    ("--xla_force_host_platform_device_count=2", None),
    (f"--xla_backend_extra_options={OPTION}=1000000", 1_000_000),
    (f"--xla_force_host_platform_device_count=2 --xla_backend_extra_options={OPTION}=0", 0),
    (f'--xla_backend_extra_options="other=1,{OPTION}=4096"', 4096),
    (f"--xla_backend_extra_options=x_{OPTION}=5", None),  # another option's name
])  # fmt: skip
def test_threshold_is_read_from_the_flags(flags, want):
    assert small_loop_threshold(flags) == want
    assert small_loops_active(flags) == (want is not None and want >= 100_000)


def test_use_small_loops_appends_the_flag_once(monkeypatch):
    monkeypatch.setattr(xla_flags, "_backend_started", lambda: False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert use_small_loops()
    flags = xla_flags.os.environ["XLA_FLAGS"]
    assert flags.startswith("--xla_force_host_platform_device_count=2 ")
    assert small_loop_threshold(flags) == xla_flags.SMALL_LOOP_BYTES
    assert use_small_loops()  # already set: unchanged
    assert xla_flags.os.environ["XLA_FLAGS"] == flags
    assert not use_small_loops(5)  # a different threshold is the user's: kept, reported
    assert xla_flags.os.environ["XLA_FLAGS"] == flags


def test_use_small_loops_leaves_the_users_options_alone(monkeypatch):
    monkeypatch.setattr(xla_flags, "_backend_started", lambda: False)
    for flags in (f"--xla_backend_extra_options={OPTION}=0", "--xla_backend_extra_options=a=1"):
        monkeypatch.setenv("XLA_FLAGS", flags)
        assert not use_small_loops()
        assert xla_flags.os.environ["XLA_FLAGS"] == flags
    monkeypatch.delenv("XLA_FLAGS")
    monkeypatch.setattr(xla_flags, "_backend_started", lambda: True)
    with pytest.warns(RuntimeWarning, match="before the first computation"):
        assert not use_small_loops()
    assert "XLA_FLAGS" not in xla_flags.os.environ
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="threshold"):
            use_small_loops(bad)


@pytest.mark.slow
def test_the_loop_of_one_scenario_is_one_kernel_in_this_process():
    """conftest turned the kernels on before the first computation, so the compiled scan of
    one scenario is a small call (one kernel), and one of 512 scenarios is not."""
    assert small_loops_active()
    sc = pj.Scenario.create(pj.Squdel.create(), pj.PaperDisturbance.create(1.0))
    st = pj.SimSettings(t_end=0.01, save=("e",))
    params = pj.LoopParams.create(pj.parameter_set(1))

    def run(p):
        return pj.simulate(p, sc, st, check=False).signals["e"]

    one = jax.jit(run).lower(params).compile().as_text()
    assert 'xla_cpu_small_call="true"' in one
    batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (512, *jnp.shape(x))), params)
    many = jax.jit(jax.vmap(run)).lower(batch).compile().as_text()
    assert 'xla_cpu_small_call="true"' not in many


def test_a_jax_outside_the_tested_range_warns():
    """This environment's JAX is in the range ``_xla`` states (pyproject: >=0.8.1,<0.11);
    another one gets a warning, not an error."""
    assert _xla.check_jax_version(jax.__version__)
    assert _xla.check_jax_version("0.8.1") and _xla.check_jax_version("0.10.9rc1")
    for version in ("0.8.0", "0.11.0", "1.0"):
        with pytest.warns(RuntimeWarning, match="tested with JAX"):
            assert not _xla.check_jax_version(version)
