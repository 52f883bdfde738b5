"""Tests run in float64 and with XLA:CPU's small-loop kernels, as the CLI does (both set here,
never in the library)."""

import pathlib

import jax
import pytest

from piezojax._xla.flags import use_small_loops

jax.config.update("jax_enable_x64", True)
use_small_loops()

SHARED = pathlib.Path(__file__).resolve().parents[2] / "shared"


@pytest.fixture(scope="session")
def shared_data() -> pathlib.Path:
    """``../shared/data`` beside the checkout (tests read external data from there)."""
    path = SHARED / "data"
    if not path.is_dir():
        pytest.skip(f"shared data not found at {path}")
    return path


@pytest.fixture
def x64_disabled():
    """JAX in float32 for the duration of a test (restored afterwards)."""
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", False)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", previous)
