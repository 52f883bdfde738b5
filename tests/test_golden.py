"""The golden outputs (tests/golden/golden.json, written by tools/record_golden.py): every
simulate configuration of ``configs/`` at 1 s and a short sweep give today's numbers to
rounding. The safety net of a refactoring that must not change the numbers; a change that is
meant to change them records them again and says why.

Tolerance: ``rounding.rounding_atol`` of each signal, metric or column over the run's steps and
stages (tests/rounding.py derives it): another compiled arrangement of the same equations, on
another CPU, stays inside it; a change of the model or the wiring anywhere does not."""

import importlib.util
import json
import math
import pathlib
import warnings

import numpy as np
import pytest
from rounding import rounding_atol

from piezojax.sim.integrate import tableau

ROOT = pathlib.Path(__file__).resolve().parents[1]
GOLDEN = json.loads((ROOT / "tests" / "golden" / "golden.json").read_text())


def _recorder():
    spec = importlib.util.spec_from_file_location(
        "record_golden", ROOT / "tools" / "record_golden.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


RECORD = _recorder()


def assert_close(name: str, got, want, method: str, n_steps: int, dtype: str) -> None:
    """``got`` equals the golden ``want`` to the rounding of ``n_steps`` steps of ``method`` in
    ``dtype`` (the eps of the run's own precision)."""
    got, want = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
    assert got.shape == want.shape, (name, got.shape, want.shape)
    finite = np.isfinite(want)
    assert np.array_equal(finite, np.isfinite(got)), name
    if not finite.any():
        return
    ref = want[finite].astype(dtype)
    atol = rounding_atol(ref, steps=n_steps, stages=tableau(method).stages)
    err = float(np.max(np.abs(got[finite] - want[finite])))
    assert err <= atol, f"{name}: differs by {err:.3g} > {atol:.3g}"


def test_every_simulate_config_is_golden():
    assert sorted(GOLDEN["simulate"]) == sorted(p.name for p in RECORD.simulate_configs())


@pytest.mark.parametrize("name", sorted(GOLDEN["simulate"]))
def test_simulate_config_matches_its_golden(name):
    want = GOLDEN["simulate"][name]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # B <= |Gamma| of sets 2, 3 (SPEC §1)
        got = RECORD.simulate_golden(ROOT / "configs" / name)
    assert got["n_steps"] == want["n_steps"] and got["method"] == want["method"]
    assert sorted(got["signals"]) == sorted(want["signals"])
    for k, v in want["signals"].items():
        assert_close(
            f"{name}: {k}", got["signals"][k], v, want["method"], want["n_steps"], want["dtype"]
        )
    for k, v in want["metrics"].items():
        assert_close(
            f"{name}: {k}", got["metrics"][k], v, want["method"], want["n_steps"], want["dtype"]
        )


@pytest.mark.slow
def test_sweep_matches_its_golden():
    want = GOLDEN["sweep"]
    got = RECORD.sweep_golden()
    assert sorted(got["columns"]) == sorted(want["columns"])
    for k, v in want["columns"].items():
        assert_close(
            f"sweep {k}", got["columns"][k], v, want["method"], want["n_steps"], want["dtype"]
        )


FIT_GOLDEN = json.loads((ROOT / "tests" / "golden" / "fits.json").read_text())


def test_every_fit_golden_is_a_shipped_config():
    assert sorted(FIT_GOLDEN["fits"]) == sorted(RECORD.FITS)
    assert all((ROOT / "configs" / name).is_file() for name in RECORD.FITS)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(FIT_GOLDEN["fits"]))
def test_fit_matches_its_golden(name, tmp_path, shared_data):
    """A fit converges to the golden minimum, within what its stopping rule allows.

    The fit stops when the cost J falls by less than ``ftol`` (relative) in an iteration, so a
    run that differs by rounding stops within about ``ftol * J`` of the same minimum: the costs
    agree to ``2 ftol J``. Near the minimum ``J - J* = ½ δᵀHδ`` and the reported covariance is
    ``C = 2 J/(N - p) H⁻¹``, so that gap moves parameter i by at most
    ``se_i sqrt((N - p) ftol)`` (``se_i`` its standard error); twice that for two runs, plus
    the step rule's ``2 xtol (|p_i| + xtol)``."""
    from piezojax.config.fit import load_fit_config

    want = FIT_GOLDEN["fits"][name]
    got = RECORD.fit_golden(name, tmp_path)
    opts = load_fit_config(ROOT / "configs" / name).options
    assert (got["exit_code"], got["converged"]) == (want["exit_code"], want["converged"])
    assert got["free_names"] == want["free_names"] and got["n_samples"] == want["n_samples"]
    n, ftol, xtol = want["n_samples"], opts.ftol, opts.xtol
    assert abs(got["cost"] - want["cost"]) <= 2 * ftol * want["cost"], (got["cost"], want["cost"])
    for k, v in want["params"].items():
        g, w = np.ravel(got["params"][k]), np.ravel(v)
        if k not in want["free_names"]:
            assert np.array_equal(g, w), k  # fixed: the config's value, no arithmetic
            continue
        se = np.ravel(np.asarray(want["std_errors"][k], dtype=float))  # fit.json writes "inf"
        tol = 2 * se * math.sqrt((n - len(want["free_names"])) * ftol) + 2 * xtol * (abs(w) + xtol)
        assert np.all(np.abs(g - w) <= tol), f"{name}: {k} = {g} differs from {w} by > {tol}"
