"""Tests run in float64 and with XLA:CPU's small-loop kernels, as the CLI does (both set here,
never in the library).

A run's processes (the pytest-xdist workers and the subprocesses that tests start) share one XLA
compilation cache: a directory made for the run and removed at its end, so that a program that
two workers, or two tests' wrappers of the same function, compile is compiled once per run. No
run reads what an earlier one left, so a run from a fresh clone takes what any run takes; set
``PIEZOJAX_TEST_XLA_CACHE=0`` to compile every program in every process (docs/testing.md).
The default suite compiles at XLA's backend optimisation level 0 (below)."""

import os
import pathlib
import shutil
import tempfile

#: ``make test`` compiles with XLA:CPU's backend optimisation level 0: compiling is most of the
#: suite's time, and the level changes results only by rounding (which fused multiply-adds
#: LLVM forms), which every tolerance of the suite allows. ``make test-slow`` compiles at the
#: default level (``PIEZOJAX_TEST_FAST_COMPILE=0``). Set before JAX starts its backend, and
#: inherited by the processes that tests start.
if os.environ.get("PIEZOJAX_TEST_FAST_COMPILE", "1") != "0":
    _flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" not in _flags:
        os.environ["XLA_FLAGS"] = f"{_flags} --xla_backend_optimization_level=0".strip()

import jax  # noqa: E402
import pytest  # noqa: E402

from piezojax._xla.flags import use_small_loops  # noqa: E402

jax.config.update("jax_enable_x64", True)
use_small_loops()

SHARED = pathlib.Path(__file__).resolve().parents[2] / "shared"

#: The cache's settings, as the environment variables that JAX reads when it is imported (by the
#: xdist workers and the subprocesses); ``pytest_configure`` applies them to this process.
XLA_CACHE_ENV = dict(JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                     JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="-1")  # fmt: skip


def pytest_configure(config):
    """The run's compilation cache: made by the controlling process (xdist's, or the only one)
    and inherited through the environment by every process it starts."""
    # xdist hands out the units in this order (pytest_collection_modifyitems), not re-sorted by
    # their number of tests (``--no-loadscope-reorder`` of pytest-xdist >= 3.8: set here, as the
    # lowest version that pyproject.toml admits would refuse it on the command line)
    config.option.loadscopereorder = False
    if os.environ.get("PIEZOJAX_TEST_XLA_CACHE", "1") == "0":
        # nor the CLI's own default cache (~/.cache/piezojax) in the subprocesses
        os.environ.setdefault("PIEZOJAX_NO_COMPILE_CACHE", "1")
        return
    if not hasattr(config, "workerinput"):
        config.piezojax_xla_cache = tempfile.mkdtemp(prefix="piezojax-test-xla-cache-")
        os.environ.update(XLA_CACHE_ENV, JAX_COMPILATION_CACHE_DIR=config.piezojax_xla_cache)
    elif "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        return
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


def pytest_unconfigure(config):
    path = getattr(config, "piezojax_xla_cache", None)
    if path is not None:
        shutil.rmtree(path, ignore_errors=True)


#: The modules whose tests run as one unit (an xdist group), longest first (their default-suite
#: time measured on two cores, docs/testing.md): pytest-xdist (``make test``: ``--dist
#: loadgroup``) hands out work in the order of the collection, so that no long unit starts last
#: while the other worker idles. A module missing here runs after these, in file order.
LONGEST_FIRST = (
    "test_identify", "test_hysteresis_models", "test_tune", "test_cli", "test_drive_plants",
    "test_export", "test_sweep", "test_export_emit", "test_digital", "test_fit_plant",
    "test_fit_plant_studies", "test_compile_cache",
    "test_hostile_identify", "test_output_safety", "test_scenarios", "test_delay",
    "test_nonsmooth", "test_plots", "test_metrics", "test_api", "test_signals",
    "test_identify_cli", "test_gauges", "test_reproduction", "test_docs", "test_hostile_sizes",
    "test_attack", "test_golden", "test_configs_run",
)  # fmt: skip

#: Modules whose tests share no compiled program, fixture or subprocess: each of their tests is
#: a unit of work of its own, handed out last, so that the short units fill the end of the run
#: on both workers. Every other module is one unit, run by one worker, which compiles what its
#: tests share once.
INDEPENDENT_TESTS = {"test_sensitivity", "test_closed_loop", "test_gradients"}


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    last = len(rank) + 1
    for item in items:
        if item.path.stem not in INDEPENDENT_TESTS:
            item.add_marker(pytest.mark.xdist_group(item.path.stem))
    # stable: in file order within a rank
    items.sort(key=lambda item: last if item.path.stem in INDEPENDENT_TESTS
               else rank.get(item.path.stem, len(rank)))  # fmt: skip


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


@pytest.fixture(autouse=True)
def _no_program_store_after_a_cli_test():
    """A CLI command run in this process (``main([...])``) turns on the persistent cache's store
    of exported programs (``piezojax._xla.cache``) for the process, as a command does; the next
    test starts without it, so that library tests see the library's own behaviour."""
    yield
    from piezojax._xla import cache

    cache._executables = None
    cache._loaded.clear()
