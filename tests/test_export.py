"""``piezojax export`` and its back-to-back checks (issue 21 §3-4): the generated controller
compiles under the strict flags in both precisions, ``check.c`` replays ``test_vectors.csv`` and
passes (and fails when it should), the C runs in the loop against the simulator's plant (SIL),
the float32 build cross-compiles for a Cortex-M4F, and bad input is one line with exit 2.

Tolerance of the SIL and the replay: at each sample the C and the JAX ``controller_step`` start
from the same state with the same inputs, so they differ only by the rounding of each operation:
IEEE 754 makes +, -, *, / and sqrt correctly rounded in both, and the elementary functions
(tanh, exp, ...) of libm and of XLA differ by a few ulp (up to 7 in float64, 4 in float32, as
measured by ``export.rounding``), and XLA may fuse a*b + c (half an ulp of |ab|). Each result
t_k thus differs by a relative U eps at most (U = ``rounding.ULPS`` = 16, twice the largest
difference seen; eps = 2^-52 or 2^-23), which moves the output y by at most U eps S to first
order, S = sum_k |t_k dy/dt_k| the condition number of y with respect to every intermediate of
the step at that sample (``rounding.sensitivity``, exact by forward-mode differentiation).
v_k is computed before the substeps, so its S is that of the step with zero substeps
(``export.vectors.v_tolerance``). The trajectory's deviation from the pure JAX held loop is
reported, not bounded (the feedback lets it grow). Euler where the integrator does not matter.
"""

import contextlib
import io
import json
import pathlib
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest
import tomli_w
from test_output_safety import _interrupt_when

from piezojax import cli
from piezojax.config.common import read_toml
from piezojax.config.simulation import parse_config
from piezojax.export import compiler
from piezojax.export.controller import export_controller
from piezojax.export.sil import run_sil
from piezojax.export.vectors import read_csv
from piezojax.sim.run import simulate

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.toml"
CC = compiler.find_cc()
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler (cc, gcc or clang) on PATH")
ARM = shutil.which("arm-none-eabi-gcc")
EXTRA_FLAGS = ("-Wshadow", "-Wdouble-promotion", "-Wfloat-conversion", "-Wundef")
REALS = {"float64": "double", "float32": "float"}


def held_raw(kind="blf", G=1.0, t_end=0.3, method="euler", **sim):
    """configs/paper.toml in the held sampled mode: Ts = 1 ms, dt = Ts/10, the letter's
    disturbance G (2 cos t + 1)."""
    raw = read_toml(PAPER)
    raw["controller"]["kind"] = kind
    if kind != "blf":
        for k in ("k1", "k2", "L1", "M1", "L2", "M2"):
            raw["controller"].pop(k)
    raw["disturbance"]["gain"] = G
    raw["simulation"].update(mode="sampled", Ts=1e-3, dt=1e-4, measurement="held",
                             method=method, t_end=t_end, **sim)  # fmt: skip
    return raw


def write_config(path: pathlib.Path, raw: dict) -> pathlib.Path:
    path.write_text(tomli_w.dumps(raw))
    return path


def run(*argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def one_error_line(err: str, *needles: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("piezojax: error: "), err
    for n in needles:
        assert n in lines[0], f"{n!r} not in {lines[0]!r}"


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """The short blf configuration exported in both precisions (the CLI for float32, the API
    for float64), each written into a directory of its own."""
    out = {}
    config = parse_config(held_raw())
    d = tmp_path_factory.mktemp("export_float64")
    exp = export_controller(config, "float64", config_path="held.toml")
    for name, text in exp.files.items():
        (d / name).write_text(text)
    out["float64"] = (d, exp)
    src = write_config(tmp_path_factory.mktemp("cfg") / "held.toml", held_raw())
    d = tmp_path_factory.mktemp("cli") / "out"
    rc, so, se = run("export", src, "--out", d, "--precision", "float32")
    assert rc == 0, se
    out["float32"] = (d, json.loads((d / "export.json").read_text()), src, so)
    return out


def _dir(exported, precision):
    return exported[precision][0]


# --- the generated files ------------------------------------------------------------------


@needs_cc
@pytest.mark.parametrize("precision", REALS)
def test_generated_files_compile_cleanly(exported, tmp_path, precision):
    """The controller and check.c under exactly the flags of issue 21, and with no warning at
    all (also -Wshadow -Wdouble-promotion -Wfloat-conversion -Wundef)."""
    d = _dir(exported, precision)
    for src in ("piezo_controller.c", "check.c"):
        cmd = [CC, *compiler.STRICT_FLAGS, *EXTRA_FLAGS, "-c", "-o", str(tmp_path / "x.o"),
               str(d / src)]  # fmt: skip
        r = subprocess.run(cmd, capture_output=True, text=True)
        assert r.returncode == 0 and not r.stderr, (src, r.stderr)


@pytest.mark.parametrize("precision", REALS)
def test_api_and_named_values(exported, precision):
    d = _dir(exported, precision)
    h, c = (d / "piezo_controller.h").read_text(), (d / "piezo_controller.c").read_text()
    real = REALS[precision]
    assert f"typedef {real} piezo_real;" in h
    assert f"#define PIEZO_PRECISION_FLOAT32 {int(real == 'float')}" in h
    for proto in ("void piezo_ctrl_init(piezo_ctrl_state *s);",
                  "piezo_real piezo_ctrl_step(piezo_ctrl_state *s, piezo_real y, piezo_real f_ref,",
                  "piezo_real piezo_ctrl_voltage(const piezo_ctrl_state *s);"):  # fmt: skip
        assert proto in h, proto
    assert re.search(r"typedef struct \{[^}]*\} piezo_ctrl_state;", h)
    for name in ("PIEZO_TS", "PIEZO_DT", "PIEZO_SUBSTEPS", "PIEZO_MODEL_a1", "PIEZO_MODEL_Gamma",
                 "PIEZO_OBSERVER_K1", "PIEZO_OBSERVER_K3", "PIEZO_GAIN_l", "PIEZO_GAIN_k1",
                 "PIEZO_GAIN_M2", "PIEZO_INIT_f_hat"):  # fmt: skip
        assert re.search(rf"^#define {name} ", h, re.M), name
    # the law's gains and the model are read by name, not as anonymous literals
    for name in ("PIEZO_GAIN_k1", "PIEZO_GAIN_l", "PIEZO_MODEL_a2", "PIEZO_OBSERVER_K2"):
        assert name in c, name
    assert re.findall(r"#include.*", c) == ["#include <math.h>", '#include "piezo_controller.h"']
    for word in ("static", "malloc", "free", "goto", "extern"):
        assert not re.search(rf"\b{word}\b", c + h), word
    for fn in ("piezo_ctrl_init", "piezo_ctrl_step", "piezo_ctrl_voltage"):  # no recursion
        assert c.count(f"{fn}(") == 1, fn
    if real == "float":  # no double arithmetic (comments aside)
        assert not re.search(r"\bdouble\b", re.sub(r"/\*.*?\*/", "", c + h, flags=re.S))


def test_export_json_and_config_recorded(exported):
    import hashlib

    d, info, src, stdout = exported["float32"]
    assert info["config_sha256"] == hashlib.sha256(src.read_bytes()).hexdigest()
    assert (d / "config.toml").read_bytes() == src.read_bytes()
    assert info["precision"] == "float32" and info["c_type"] == "float"
    assert info["state_bytes"] == 6 * 4 and info["flops_per_step"] > 0
    assert info["flops_per_step"] == sum(info["flops_by_primitive"].values())
    assert info["piezojax_version"] and info["law"] == "blf"
    assert sorted(p.name for p in d.iterdir() if not p.name.startswith(".")) == info["files"]
    assert "flops per step" in stdout and "state 24 bytes" in stdout
    exp = exported["float64"][1]
    assert exp.info["state_bytes"] == 6 * 8


def test_vectors_are_the_held_loop(exported):
    """In float64 the vectors' inputs, states and v are those of the configuration's own held
    loop (``simulate``): the same function, compiled in another program (rounding apart)."""
    exp = exported["float64"][1]
    vec = read_csv(exp.files["test_vectors.csv"])
    n = len(vec["k"])
    config = parse_config(held_raw())
    traj = simulate(config.params, config.scenario, config.settings)
    for col, sig in (("y", "f"), ("f_ref", "f_ref"), ("u", "u"), ("f_hat", "f_hat"),
                     ("int_e", "int_e"), ("v", "u_dot")):  # fmt: skip
        want = np.asarray(traj[sig])[:n]
        # rounding of two compilations of the same sums, through a loop that is stable: a few
        # hundred ulp of the signal's scale
        np.testing.assert_allclose(vec[col], want, rtol=0, atol=1e-12 * (1 + np.abs(want).max()))
    assert np.all(vec["tol_v"] > 0) and np.isfinite(vec["tol_u_next"]).sum() == 16


# --- the replay ---------------------------------------------------------------------------


def _build_check(d: pathlib.Path, tmp: pathlib.Path) -> pathlib.Path:
    exe = tmp / "check"
    cmd = [CC, *compiler.STRICT_FLAGS, "-o", str(exe), str(d / "check.c"),
           str(d / "piezo_controller.c"), "-lm"]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return exe


def _report(stdout: str) -> dict:
    return dict(re.findall(r"^(\w+) = (\S+)$", stdout, re.M))


@needs_cc
@pytest.mark.parametrize("precision", REALS)
def test_check_replays_the_vectors(exported, tmp_path, precision):
    d = _dir(exported, precision)
    exe = _build_check(d, tmp_path)
    r = subprocess.run([str(exe), str(d / "test_vectors.csv")], capture_output=True, text=True)
    print(r.stdout)
    assert r.returncode == 0, r.stdout + r.stderr
    rep = _report(r.stdout)
    assert rep["init_exact"] == "yes" and rep["rows_over_tolerance"] == "0"
    assert float(rep["one_step_worst_ratio_v"]) <= 1 and int(rep["one_step_state_rows"]) == 16
    assert r.stdout.strip().endswith("check: PASS")


@needs_cc
def test_check_fails_on_a_wrong_controller(exported, tmp_path):
    """The replay can fail: a gain off by one part in 10^9 (a controller that is not the
    vectors'), or one expected v off by 10 of its tolerances."""
    d = _dir(exported, "float64")
    bad = tmp_path / "bad"
    shutil.copytree(d, bad)
    h = (bad / "piezo_controller.h").read_text()
    k1 = re.search(r"^#define PIEZO_GAIN_k1 (\S+)", h, re.M).group(1)
    (bad / "piezo_controller.h").write_text(
        h.replace(
            f"#define PIEZO_GAIN_k1 {k1}", f"#define PIEZO_GAIN_k1 {float(k1) * (1 + 1e-9)!r}"
        )
    )
    exe = _build_check(bad, tmp_path)
    r = subprocess.run([str(exe), str(d / "test_vectors.csv")], capture_output=True, text=True)
    assert r.returncode == 1 and "check: FAIL" in r.stdout, r.stdout
    exe = _build_check(d, tmp_path)
    lines = (d / "test_vectors.csv").read_text().splitlines()
    cols = lines[0].split(",")
    row = lines[5].split(",")
    iv, it = cols.index("v"), cols.index("tol_v")
    row[iv] = repr(float(row[iv]) + 10 * float(row[it]))
    (bad / "test_vectors.csv").write_text("\n".join([*lines[:5], ",".join(row), *lines[6:]]) + "\n")
    r = subprocess.run([str(exe), str(bad / "test_vectors.csv")], capture_output=True, text=True)
    assert r.returncode == 1 and "rows_over_tolerance = 1" in r.stdout, r.stdout
    (bad / "test_vectors.csv").write_text("k,t\n1,2\n")
    r = subprocess.run([str(exe), str(bad / "test_vectors.csv")], capture_output=True, text=True)
    assert r.returncode == 2 and "not the test_vectors.csv" in r.stderr


# --- software in the loop -----------------------------------------------------------------


def _sil_checks(res, *, barrier: bool):
    s = res.summary()
    print(json.dumps(s, indent=1))
    assert res.worst_ratio <= 1, (res.max_deviation, res.worst_ratio)
    assert res.state_worst_ratio <= 1
    assert np.all(np.isfinite(res.v_c)) and np.all(np.isfinite(res.f))
    if barrier:
        assert res.barrier_held, res.max_abs_e
    return s


@needs_cc
def test_sil_short_blf_double():
    """0.5 s of the blf loop with the C in it: v agrees with JAX at every sample within the
    derived bound; the trajectory stays on the pure JAX loop's (double: to rounding)."""
    config = parse_config(held_raw(t_end=0.5))
    res = run_sil(config, "float64", state_rows=0)  # the replay checks the state after a step
    s = _sil_checks(res, barrier=True)
    assert s["samples"] == 501 and s["state_rows"] == 0
    # double: the two loops differ by the rounding that the feedback carries, far below the
    # signals' scale (reported bound: 1e-9 of it)
    assert s["loop_max_dev_f"] < 1e-9 and s["loop_max_dev_v"] < 1e-9 * np.abs(res.v_c).max()


#: The 10 s scenarios of the letter: the barrier law under G = 1, the baselines under G = 3
#: (Fig. 8), dopri5 as the paper's ode5.
SCENARIOS = {"blf": 1.0, "pi_ff": 3.0, "smc_ff": 3.0}


@needs_cc
@pytest.mark.slow
@pytest.mark.parametrize("kind", SCENARIOS)
def test_sil_10s(kind, record_property):
    config = parse_config(held_raw(kind, G=SCENARIOS[kind], t_end=10.0, method="dopri5"))
    double = run_sil(config, "float64")
    s = _sil_checks(double, barrier=kind == "blf")
    single = run_sil(config, "float32")
    s32 = _sil_checks(single, barrier=kind == "blf")
    # float: the deviation from double, reported
    dev = dict(f=float(np.max(np.abs(single.f - double.f))),
               v=float(np.max(np.abs(single.v_c - double.v_c))))  # fmt: skip
    print(f"{kind}: float32 - float64: max|df| = {dev['f']:.3g} mN, max|dv| = {dev['v']:.3g} V/s")
    for k, v in (("double", s), ("float", s32), ("float_minus_double", dev)):
        record_property(f"{kind}_{k}", json.dumps(v))
    assert s["samples"] == 10001 and s["loop_max_dev_f"] < 1e-9


# --- a real target ------------------------------------------------------------------------


@pytest.mark.skipif(ARM is None, reason="arm-none-eabi-gcc not on PATH (make firmware-tools)")
def test_cortex_m4f_build(exported, tmp_path):
    """The float32 build cross-compiled for a Cortex-M4F (hard-float ABI): flash and RAM from
    arm-none-eabi-size."""
    d = _dir(exported, "float32")
    obj = tmp_path / "piezo_controller.o"
    cmd = [ARM, "-std=c99", "-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16",
           "-mfloat-abi=hard", "-Os", "-Wall", "-Wextra", "-Werror", "-pedantic", "-c",
           str(d / "piezo_controller.c"), "-o", str(obj)]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0 and not r.stderr, r.stderr
    size = subprocess.run([shutil.which("arm-none-eabi-size"), str(obj)], capture_output=True,
                          text=True, check=True).stdout  # fmt: skip
    text, data, bss = (int(x) for x in size.splitlines()[1].split()[:3])
    print(f"Cortex-M4F: flash (text + data) = {text + data} B, RAM (data + bss) = {data + bss} B")
    assert text > 0 and data + bss == 0  # no mutable global: the state is the caller's
    # no call to a double-precision function: the FPU does single precision only
    syms = subprocess.run([shutil.which("arm-none-eabi-nm"), "-u", str(obj)], capture_output=True,
                          text=True, check=True).stdout  # fmt: skip
    assert not re.search(r"\b(tanh|exp|log|sqrt|__aeabi_d\w+)\b", syms), syms


QEMU = shutil.which("qemu-system-arm")


@pytest.mark.skipif(ARM is None or QEMU is None,
                    reason="arm-none-eabi-gcc or qemu-system-arm not on PATH")  # fmt: skip
def test_check_on_an_emulated_cortex_m4f(exported, tmp_path):
    """Processor in the loop: check.c and the float32 controller on QEMU's MPS2 AN386 board
    (Cortex-M4F, newlib's libm), reading test_vectors.csv through semihosting, pass; a wrong
    row fails there too (the exit status comes back from the board)."""
    d = tmp_path / "pil"
    shutil.copytree(_dir(exported, "float32"), d)
    from piezojax.export._files import qemu_commands

    *build, emulate = qemu_commands()
    for cmd in build:
        r = subprocess.run(cmd.split(), cwd=d, capture_output=True, text=True)
        assert r.returncode == 0, (cmd, r.stderr)
    r = subprocess.run(emulate.split(), cwd=d, capture_output=True, text=True, timeout=120)
    print(r.stdout)
    assert r.returncode == 0 and r.stdout.strip().endswith("check: PASS"), r.stdout + r.stderr
    assert float(_report(r.stdout)["one_step_worst_ratio_v"]) <= 1
    lines = (d / "test_vectors.csv").read_text().splitlines()
    cols, row = lines[0].split(","), lines[3].split(",")
    row[cols.index("v")] = repr(float(row[cols.index("v")]) * (1 + 1e-3) + 1e-3)
    (d / "test_vectors.csv").write_text("\n".join([*lines[:3], ",".join(row), *lines[4:]]) + "\n")
    r = subprocess.run(emulate.split(), cwd=d, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "check: FAIL" in r.stdout, r.stdout + r.stderr


# --- bad input ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "edit, needles",
    [
        (dict(kind="blf_full_state", measurement="continuous"),
         ("controller.kind = 'blf_full_state' cannot be exported", "blf, pi_ff, smc_ff")),
        (dict(mode="paper"), ("mode = 'paper' cannot be exported", "SPEC §3", "mode = 'sampled'")),
        (dict(measurement="continuous"),
         ("measurement = 'continuous' cannot be exported", "measurement = 'held'")),
        (dict(Ts=1.05e-3), ("Ts = 0.00105 must be a multiple of dt = 0.0001",)),
    ],
)  # fmt: skip
def test_bad_config_is_one_line(tmp_path, edit, needles):
    raw = held_raw(edit.pop("kind", "blf"))
    raw["simulation"].update(edit)
    if raw["simulation"]["mode"] == "paper":
        for k in ("Ts", "measurement"):
            raw["simulation"].pop(k)
    src = write_config(tmp_path / "bad.toml", raw)
    rc, _, err = run("export", src, "--out", tmp_path / "out")
    assert rc == 2
    one_error_line(err, *needles)
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out.*"))


def test_bad_precision_and_outputs(tmp_path):
    src = write_config(tmp_path / "held.toml", held_raw())
    rc, _, err = run("export", src, "--out", tmp_path / "o", "--precision", "float16")
    assert rc == 2
    one_error_line(err, "invalid choice: 'float16'", "float64", "float32")
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "mine.txt").write_text("keep")
    rc, _, err = run("export", src, "--out", taken)
    assert rc == 2
    one_error_line(err, "already exists; pass --force")
    rc, _, err = run("export", src, "--out", taken, "--force")
    assert rc == 2
    one_error_line(err, "was not written by piezojax")
    assert (taken / "mine.txt").read_text() == "keep"


def test_force_replaces_an_export(exported, tmp_path):
    d, _, src, _ = exported["float32"]
    copy = tmp_path / "out"
    shutil.copytree(d, copy)
    (copy / "stale.txt").write_text("old")
    rc, _, err = run("export", src, "--out", copy, "--force")
    assert rc == 0, err
    assert not (copy / "stale.txt").exists() and (copy / "piezo_controller.c").is_file()


@pytest.mark.slow
def test_ctrl_c_exits_130_and_leaves_nothing(tmp_path):
    """Interrupted while it works (the staging directory exists): exit 130, one line, no
    DIR and no staging directory left."""
    src = write_config(tmp_path / "held.toml", held_raw())
    cmd = [sys.executable, "-m", "piezojax", "export", str(src), "--out", "out"]
    rc, err = _interrupt_when(cmd, tmp_path, lambda: bool(list(tmp_path.glob(".out.*.partial"))))
    assert rc == 130, err
    assert err.strip().splitlines() == ["piezojax: error: interrupted"], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["held.toml"]
