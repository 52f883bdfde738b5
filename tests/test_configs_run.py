"""Every configuration shipped in ``configs/`` runs from the command line, end to end (issue:
hostile input, item 11: a shipped config that crashes after its work is a defect no unit test
saw). Each is shortened where its full run is slow: a 0.3 s horizon, a few draws, iterations or
starts, a 0.4 s data window; nothing else changes, so every code path the config selects (model,
mode, family, printing of the results) still runs.

The default suite reads every config at full size as its subcommand does before the work
(``test_shipped_config_parses``); the end-to-end runs are in ``make test-slow`` (each compiles
its own programs; the command lines of simulate, sweep, fit, predict and export run end to end
in the default suite on small configs of their own: test_cli, test_sweep, test_identify_cli,
test_hostile_identify, test_export; those of tune, attack and compare in make test-slow)."""

import pathlib
import tomllib

import numpy as np
import pytest
import tomli_w
from test_cli import run

from piezojax.config.attack import parse_attack_config
from piezojax.config.compare import load_compare_config
from piezojax.config.fit import load_fit_config
from piezojax.config.simulation import load_config
from piezojax.config.sweep import parse_sweep_config
from piezojax.config.tune import parse_tune_config

CONFIGS = pathlib.Path(__file__).resolve().parents[1] / "configs"
ALL = sorted(p.name for p in CONFIGS.glob("*.toml"))

#: [section] key -> shortened value (applied only where the config has the section).
SHORTER = {
    "simulation": dict(t_end=0.3),
    "sweep": dict(draws=2),
    "tune": dict(iterations=2, batch=2, eval_every=1),
    "tune.sets": dict(train=2, validation=2, test=2),
    "attack": dict(starts=2, iterations=2, bisection_steps=1, max_doublings=1, spacing=0.1),
    "optimizer": dict(warm_start_steps=2),
}


def command(raw: dict) -> str:
    for section, cmd in (("sweep", "sweep"), ("tune", "tune"), ("attack", "attack"),
                         ("compare", "compare"), ("model", "fit")):  # fmt: skip
        if section in raw:
            return cmd
    return "simulate"


def shortened(raw: dict, source: pathlib.Path) -> dict:
    raw = tomllib.loads(tomli_w.dumps(raw))  # a deep copy
    for dotted, values in SHORTER.items():
        table = raw
        for part in dotted.split("."):
            table = table.get(part) if isinstance(table, dict) else None
        if isinstance(table, dict):
            table.update(values)
    if "data" in raw:
        d = raw["data"]
        d["file"] = str((source.parent / d["file"]).resolve()) if "file" in d else None
        if d["file"] is not None:
            d["t_end"] = d.get("t_start", 0.0) + 0.4
    return raw


def voltage(t: float) -> tuple[float, float]:
    """u(t) [V] and u'(t) [V/s]: a 1 Hz loop with a 7 Hz ripple, so that the record excites
    both the lag and the hysteresis."""
    w1, w7 = 2 * np.pi, 14 * np.pi
    u = 60 - 50 * np.cos(w1 * t) + 10 * np.sin(w7 * t)
    return u, 50 * w1 * np.sin(w1 * t) + 10 * w7 * np.cos(w7 * t)


def force_record(path: pathlib.Path) -> pathlib.Path:
    """A voltage/force record of Table I set 1's force model (SPEC §1), RK4 at 0.2 ms, for the
    config that ships without data (``fit_force.toml``), 1 s."""
    a1, a2, a3, a4, a5 = 1.035957, 0.828055, 0.221524, 0.768640, 0.205629
    A, B, G = 0.40648, 0.40648, 0.00833
    dt, n = 2e-4, 5000
    t = np.arange(n) * dt
    f, h = 0.0, 0.0
    rows = []
    for k in range(n):
        rows.append((t[k], voltage(t[k])[0], f))

        def rate(x, tk):
            u, du = voltage(tk)
            dh = A * du - B * abs(du) * x[1] - G * du * abs(x[1])
            return np.array([-a1 * x[0] + a2 * du + a3 * u - a4 * dh - a5 * x[1], dh])

        x = np.array([f, h])
        k1 = rate(x, t[k])
        k2 = rate(x + dt / 2 * k1, t[k] + dt / 2)
        k3 = rate(x + dt / 2 * k2, t[k] + dt / 2)
        k4 = rate(x + dt * k3, t[k] + dt)
        f, h = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.savetxt(path, rows, delimiter=",", header="time_s,voltage_V,force_mN", comments="")
    return path


def write_shortened(name: str, tmp: pathlib.Path) -> pathlib.Path:
    source = CONFIGS / name
    raw = tomllib.loads(source.read_text())
    if "compare" in raw:
        for entry in raw["compare"]["configs"]:
            write_shortened(entry, tmp)
        start = min(
            tomllib.loads((CONFIGS / e).read_text())["data"].get("t_start", 0.0)
            for e in raw["compare"]["configs"]
        )
        raw["compare"].update(test_start=start + 0.4, test_end=start + 0.6)
    else:
        raw = shortened(raw, source)
    if raw.get("data", {}).get("file", "") is None:
        raw["data"]["file"] = str(force_record(tmp / "record.csv"))
    path = tmp / name
    path.write_text(tomli_w.dumps(raw))
    return path


#: The configs run end to end in the default suite (none: module docstring).
DEFAULT: set[str] = set()

#: Configs whose plant is a fit (``[plant] fit``) -> the shipped fit config that makes it (the
#: walkthrough's first step). Reading them needs that fit run at full size (a shortened fit need
#: not converge, and a fit that did not converge is not a plant), so they are in make test-slow.
FITTED = {"tune_bench.toml": "fit_piezo.toml"}


@pytest.fixture(scope="module")
def fits(tmp_path_factory, shared_data) -> dict[str, pathlib.Path]:
    """fit.json of each config of ``FITTED``' values, made by ``piezojax fit`` at full size."""
    out = {}
    for source in sorted(set(FITTED.values())):
        raw = tomllib.loads((CONFIGS / source).read_text())
        raw["data"]["file"] = str((CONFIGS / raw["data"]["file"]).resolve())
        raw.setdefault("optimizer", {})["progress"] = False
        tmp = tmp_path_factory.mktemp(source.removesuffix(".toml"))
        (tmp / source).write_text(tomli_w.dumps(raw))
        rc, _, stderr = run("fit", tmp / source, "--out", tmp / "fit")
        assert rc == 0, stderr
        out[source] = tmp / "fit" / "fit.json"
    return out


def with_fit(raw: dict, name: str, fits: dict) -> dict:
    """``raw`` with its ``[plant] fit`` pointing at the fit that ``FITTED[name]`` made."""
    raw = tomllib.loads(tomli_w.dumps(raw))
    raw["plant"]["fit"] = str(fits[FITTED[name]])
    return raw


def parse_shipped(path: pathlib.Path, fits: dict | None = None):
    """What the subcommand of the config at ``path`` reads and checks before its work: the
    configuration, and a fit's record (the window of its data file); ``fits`` for ``FITTED``."""
    raw = tomllib.loads(path.read_text())
    if path.name in FITTED:
        raw = with_fit(raw, path.name, fits)
    cmd = command(raw)
    if cmd == "fit":
        cfg = load_fit_config(path)
        return cfg, cfg.record() if cfg.data.file is not None else None
    if cmd == "compare":
        spec = load_compare_config([path])
        return spec, [e.config.record(spec.data) for e in spec.entries]
    if cmd == "simulate":
        return load_config(path)
    parse = dict(sweep=parse_sweep_config, tune=parse_tune_config, attack=parse_attack_config)
    return parse[cmd](raw)


@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=pytest.mark.slow) if n in FITTED else n for n in ALL]
)
@pytest.mark.filterwarnings("ignore:plant. B = .* Lemma 5:UserWarning")  # sets 2, 3 (SPEC §1)
def test_shipped_config_parses(name, shared_data, request):
    """At full size (no shortening), with its data file where it names one."""
    fits = request.getfixturevalue("fits") if name in FITTED else None
    assert parse_shipped(CONFIGS / name, fits)


@pytest.mark.parametrize(
    "name", [n if n in DEFAULT else pytest.param(n, marks=pytest.mark.slow) for n in ALL]
)
def test_shipped_config_runs_from_the_cli(name, tmp_path, shared_data, request):
    config = write_shortened(name, tmp_path)
    if name in FITTED:
        raw = with_fit(tomllib.loads(config.read_text()), name, request.getfixturevalue("fits"))
        config.write_text(tomli_w.dumps(raw))
    cmd = command(tomllib.loads(config.read_text()))
    extra = ["--no-progress"] if cmd in ("sweep", "tune", "attack") else []
    rc, stdout, stderr = run(cmd, config, "--out", tmp_path / "out", *extra)
    assert "Traceback" not in stderr
    lines = stderr.strip().splitlines()
    if cmd == "fit" and rc == 1:
        # a fit cut short may stop before its criteria: it must still print its whole report
        # and write its files, then say so in one line (cli_identify.run_fit)
        assert lines[-1].startswith("piezojax: error: the fit did not converge"), stderr
    else:
        assert rc == 0, f"piezojax {cmd} {name}: {stderr}"
    assert "wrote" in stdout
    assert (tmp_path / "out" / ".piezojax-output").is_file()
