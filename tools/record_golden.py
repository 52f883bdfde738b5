"""Record the golden outputs that tests/test_golden.py compares against.

The safety net of a refactoring: every simulate configuration of ``configs/`` at 1 s (each
signal every 50th sample, and the trajectory metrics) and a short sweep (its per-scenario
columns). Run it only when a change of the numbers is intended, and say why in the commit:

    .venv/bin/python tools/record_golden.py      # writes tests/golden/golden.json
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
#: the horizon of the simulate goldens [s] and the stride of the recorded samples
T_END, STRIDE = 1.0, 50
#: the sweep golden: config, horizon [s], scenarios
SWEEP = ("sweep_throughput.toml", 0.3, 8)
#: sections that make a config something other than a simulate config
_OTHER = ("sweep", "tune", "attack", "model", "compare")


def simulate_configs() -> list[pathlib.Path]:
    """The simulate configurations of ``configs/``."""
    paths = sorted((ROOT / "configs").glob("*.toml"))
    return [p for p in paths if not any(k in tomllib.loads(p.read_text()) for k in _OTHER)]


def simulate_golden(path: pathlib.Path) -> dict:
    """One simulate config at ``T_END``: its settings, metrics and strided signals."""
    from piezojax.config.simulation import load_config
    from piezojax.sim.loop import simulate
    from piezojax.sim.metrics import trajectory_metrics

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
    from piezojax.studies.sweep import parse_sweep_config, run_sweep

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


def record() -> dict:
    return dict(
        simulate={p.name: simulate_golden(p) for p in simulate_configs()},
        sweep=sweep_golden(),
        jax_version=jax.__version__,
    )


def main() -> int:
    from piezojax._xla.flags import use_small_loops

    jax.config.update("jax_enable_x64", True)
    use_small_loops()
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    GOLDEN.write_text(json.dumps(record(), indent=1, allow_nan=True) + "\n")
    print(f"wrote {GOLDEN.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
