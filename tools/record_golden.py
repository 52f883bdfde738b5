"""Record the golden outputs that tests/test_golden.py compares against.

The safety net of a refactoring: every simulate configuration of ``configs/`` at 1 s (each
signal every 50th sample, and the trajectory metrics), a short sweep (its per-scenario columns)
and the fits of the configurations of ``FITS`` on the shipped records (the numbers of their
``fit.json``). Run it only when a change of the numbers is intended, and say why in the commit:

    .venv/bin/python tools/record_golden.py         # writes tests/golden/golden.json
    .venv/bin/python tools/record_golden.py --fits  # writes tests/golden/fits.json
"""

from __future__ import annotations

import json
import pathlib
import sys
import tomllib

import jax
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "golden" / "golden.json"
FIT_GOLDEN = ROOT / "tests" / "golden" / "fits.json"
#: the horizon of the simulate goldens [s] and the stride of the recorded samples
T_END, STRIDE = 1.0, 50
#: the sweep golden: config, horizon [s], scenarios
SWEEP = ("sweep_throughput.toml", 0.3, 8)
#: sections that make a config something other than a simulate config
_OTHER = ("sweep", "tune", "attack", "model", "compare")
#: the fit goldens: configurations whose record ships in ``shared/data`` (one per model family)
FITS = ("fit_piezo.toml", "fit_piezo_gbw.toml", "fit_piezo_pi.toml", "fit_piezo_creep.toml",
        "fit_piezo_2pole.toml", "fit_piezo_asym.toml", "fit_piezo_sparse.toml",
        "fit_boucwen_benchmark.toml")  # fmt: skip


def simulate_configs() -> list[pathlib.Path]:
    """The simulate configurations of ``configs/``."""
    paths = sorted((ROOT / "configs").glob("*.toml"))
    return [p for p in paths if not any(k in tomllib.loads(p.read_text()) for k in _OTHER)]


def simulate_golden(path: pathlib.Path) -> dict:
    """One simulate config at ``T_END``: its settings, metrics and strided signals."""
    from piezojax.config.simulation import load_config
    from piezojax.sim.metrics import trajectory_metrics
    from piezojax.sim.run import simulate

    config = load_config(path)
    s = config.settings.replace(t_end=T_END)
    traj = simulate(config.params, config.scenario, s)
    metrics = trajectory_metrics(traj, config.params.controller.l)
    return dict(
        method=s.method, n_steps=int(s.n_steps), dtype=config.dtype,
        metrics={k: float(np.asarray(v)) for k, v in metrics.items()},
        signals={k: np.asarray(v)[::STRIDE].tolist() for k, v in traj.signals.items()},
    )  # fmt: skip


def sweep_golden() -> dict:
    """The sweep of ``SWEEP``: its per-scenario columns."""
    from piezojax.config.sweep import parse_sweep_config
    from piezojax.studies.sweep import run_sweep

    name, t_end, n = SWEEP
    raw = tomllib.loads((ROOT / "configs" / name).read_text())
    raw["simulation"]["t_end"] = t_end
    config, spec = parse_sweep_config(raw)
    s = config.settings
    result = run_sweep(spec, config.params, config.scenario, s, progress=False, limit=n)
    return dict(
        config=name, method=s.method, n_steps=int(s.n_steps), dtype=config.dtype,
        columns={k: np.asarray(v, dtype=float).tolist() for k, v in result.columns.items()},
    )  # fmt: skip


def fit_golden(name: str, tmp: pathlib.Path) -> dict:
    """``piezojax fit configs/NAME --out TMP/...``: the numbers of its ``fit.json``."""
    import contextlib
    import io

    from piezojax.cli import main

    out = tmp / pathlib.Path(name).stem
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        code = main(["fit", str(ROOT / "configs" / name), "--out", str(out)])
    fit = json.loads((out / "fit.json").read_text())
    keep = ("params", "std_errors", "free_names", "cost", "converged", "n_samples")
    return dict({k: fit[k] for k in keep}, exit_code=code)


def record() -> dict:
    return dict(
        simulate={p.name: simulate_golden(p) for p in simulate_configs()},
        sweep=sweep_golden(),
        jax_version=jax.__version__,
    )


def record_fits() -> dict:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        fits = {name: fit_golden(name, pathlib.Path(tmp)) for name in FITS}
    return dict(fits=fits, jax_version=jax.__version__)


def main() -> int:
    fits = "--fits" in sys.argv[1:]
    if not fits:  # the CLI's fits enable float64 and the small-loop kernels themselves
        from piezojax._xla.flags import use_small_loops

        jax.config.update("jax_enable_x64", True)
        use_small_loops()
    path = FIT_GOLDEN if fits else GOLDEN
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record_fits() if fits else record(), indent=1) + "\n")
    print(f"wrote {path.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
