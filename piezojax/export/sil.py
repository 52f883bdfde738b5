r"""Software in the loop: the exported C controller against the simulator's plant (issue 21 §4).

``build(ctrl, directory)`` compiles ``piezo_controller.c`` with the system's C compiler under the
strict flags (``compiler.STRICT_FLAGS``) and loads it through ctypes. ``run_sil(config)`` closes
the loop of a held sampled configuration (SPEC §5) around it: at every sample $t_k$ the C reads
$y_k = f(t_k)$ (+ the given noise), $f^d(t_k)$, $f^{d\prime}(t_k)$ and returns $v_k$, which is
held while the true plant is integrated over the period in JAX (``sim.loop.plant_period``, one
jitted call per sample, the plant's voltage starting from the C's $u_k$, as the held loop does).

At every sample the JAX ``controller_step`` is evaluated from the same state and inputs as the C
got, and the two $v_k$ compared to the derived bound $U \varepsilon S$ of that step
(``vectors.v_tolerance``; ``vectors`` states the derivation); the state after the step too, on
``state_rows`` samples (``vectors.step_tolerance``). The trajectory is also compared with the
pure JAX held loop (``sim.run.simulate``): reported, not bounded, since the feedback lets a
rounding difference grow. ``time_c_step`` and ``time_jax_step`` time one controller step.
"""

from __future__ import annotations

import ctypes
import dataclasses
import functools
import pathlib
import subprocess
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from piezojax.export.compiler import (
    STRICT_FLAGS,
    CompileError,
    compile_shared,
    find_cc,
    struct_ctype,
)
from piezojax.export.controller import ControllerC, check_exportable, controller_c
from piezojax.export.vectors import EPS, STATE_ROWS, controller_run, step_tolerance, v_tolerance
from piezojax.sim.digital import (
    STATE_FIELDS,
    ControllerState,
    controller_init,
    controller_params,
    controller_step,
)
from piezojax.sim.loop import init, plant_period, prepare, stage_inputs
from piezojax.sim.run import simulate


@dataclasses.dataclass(frozen=True)
class CController:
    """The exported controller ``ctrl`` compiled and loaded (``lib``, ctypes), with
    ``state_type`` the ``ctypes.Structure`` of ``piezo_ctrl_state``."""

    ctrl: ControllerC
    lib: ctypes.CDLL
    state_type: type

    def init(self):
        """A new state, set by ``piezo_ctrl_init``."""
        s = self.state_type()
        self.lib.piezo_ctrl_init(ctypes.byref(s))
        return s

    def step(self, s, y: float, f_ref: float, f_ref_rate: float) -> float:
        """``piezo_ctrl_step``: $v_k$ [V/s]; advances ``s`` in place."""
        return self.lib.piezo_ctrl_step(ctypes.byref(s), y, f_ref, f_ref_rate)

    def voltage(self, s) -> float:
        """``piezo_ctrl_voltage``: u [V]."""
        return self.lib.piezo_ctrl_voltage(ctypes.byref(s))

    def values(self, s) -> list[float]:
        """The fields of ``s`` (``STATE_FIELDS``)."""
        return [getattr(s, f) for f in STATE_FIELDS]


def build(ctrl: ControllerC, directory, *, cc: str | None = None,
          flags=STRICT_FLAGS) -> CController:  # fmt: skip
    """Write ``ctrl``'s header and source into ``directory``, compile them into a shared
    library with ``flags`` and load it (``compiler.compile_shared``: ``CompileError`` with the
    compiler's message, ``FileNotFoundError`` without a compiler)."""
    d = pathlib.Path(directory)
    (d / "piezo_controller.h").write_text(ctrl.header)
    lib = compile_shared(ctrl.source, d, name="piezo_controller", flags=flags, cc=cc)
    st = struct_ctype(ctrl.init, ctrl.real, "piezo_ctrl_state")
    real = ctypes.c_float if ctrl.real == "float" else ctypes.c_double
    ptr = ctypes.POINTER(st)
    lib.piezo_ctrl_init.argtypes, lib.piezo_ctrl_init.restype = [ptr], None
    lib.piezo_ctrl_step.argtypes, lib.piezo_ctrl_step.restype = [ptr, real, real, real], real
    lib.piezo_ctrl_voltage.argtypes, lib.piezo_ctrl_voltage.restype = [ptr], real
    return CController(ctrl=ctrl, lib=lib, state_type=st)


@dataclasses.dataclass(frozen=True)
class SILResult:
    """A software-in-the-loop run: on the sample grid ``t`` [s], the true force ``f`` and the
    reference ``f_ref`` [mN], ``e = f - f_ref``, the C's voltage ``u`` [V] and ``v_c`` [V/s],
    the JAX controller's ``v_jax`` from the same state and inputs and the bound ``tol_v`` of
    their difference; ``f_loop``, ``v_loop`` of the pure JAX held loop. Scalars: ``summary``."""

    precision: str
    t: np.ndarray
    f: np.ndarray
    f_ref: np.ndarray
    e: np.ndarray
    u: np.ndarray
    v_c: np.ndarray
    v_jax: np.ndarray
    tol_v: np.ndarray
    f_loop: np.ndarray
    v_loop: np.ndarray
    l: float
    state_max_deviation: float
    state_worst_ratio: float
    state_rows: int
    wall_time_s: float

    @property
    def max_deviation(self) -> float:
        """max_k |v_c - v_jax| [V/s], one step from the same state."""
        return float(np.max(np.abs(self.v_c - self.v_jax)))

    @property
    def worst_ratio(self) -> float:
        """max_k |v_c - v_jax| / tol_k (at most 1 where the bound holds)."""
        return _worst(np.abs(self.v_c - self.v_jax), self.tol_v)

    @property
    def barrier_held(self) -> bool:
        """|e| < l at every sample (and every value finite)."""
        return bool(np.all(np.abs(self.e) < self.l))

    @property
    def max_abs_e(self) -> float:
        return float(np.max(np.abs(self.e)))

    @property
    def max_abs_e_after_1s(self) -> float:
        late = self.t >= 1.0
        return float(np.max(np.abs(self.e[late]))) if late.any() else float("nan")

    def summary(self) -> dict:
        """The scalars of the run (for JSON, for a README)."""
        return dict(
            precision=self.precision, samples=int(self.t.size), max_deviation=self.max_deviation,
            worst_ratio=self.worst_ratio, state_max_deviation=self.state_max_deviation,
            state_worst_ratio=self.state_worst_ratio, state_rows=self.state_rows,
            barrier_held=self.barrier_held, max_abs_e=self.max_abs_e,
            max_abs_e_after_1s=self.max_abs_e_after_1s,
            loop_max_dev_f=float(np.max(np.abs(self.f - self.f_loop))),
            loop_max_dev_v=float(np.max(np.abs(self.v_c - self.v_loop))),
            wall_time_s=self.wall_time_s,
        )  # fmt: skip


def _worst(d: np.ndarray, tol: np.ndarray) -> float:
    r = np.where(d == 0, 0.0, d / np.where(tol > 0, tol, np.nan))
    return float(np.nanmax(np.where(np.isnan(r) & (d != 0), np.inf, r))) if r.size else 0.0


def _plant(m, zp, v, delta, *, settings, n_x):
    """``plant_period`` on one array ``zp`` = (f, h, u, internal states...)."""
    parts = (zp[0], zp[1], zp[2]) + ((zp[3:],) if n_x else ())
    new = plant_period(m, parts, v, delta, settings)
    out = jnp.stack(new[:3])
    return jnp.concatenate([out, new[3]]) if n_x else out


_step_batch = jax.jit(jax.vmap(controller_step, in_axes=(None, 0, 0, 0, 0)))


def run_sil(config, precision: str = "float64", *, controller: CController | None = None,
            t_end: float | None = None, noise=None, state_rows: int = STATE_ROWS,
            cc: str | None = None) -> SILResult:  # fmt: skip
    """The held sampled loop of ``config`` (``check_exportable``) with its controller the
    exported C at ``precision`` (``controller``: one already built, else built in a temporary
    directory), over ``t_end`` [s] (default the configuration's); ``noise`` [mN]: the
    measurement noise of every sample (shape ``(n_steps + 1,)``), added to what the C reads
    and to the JAX loop's. The module docstring says what is compared."""
    check_exportable(config)
    s = config.settings if t_end is None else config.settings.replace(t_end=float(t_end))
    params, scenario = config.params, config.scenario
    if controller is None:
        ctrl = controller_c(controller_params(params, s), controller_init(params, scenario, s),
                            precision)  # fmt: skip
        with tempfile.TemporaryDirectory(prefix="piezojax-sil-") as tmp:
            controller = build(ctrl, tmp, cc=cc)  # the loaded library outlives its file
    ctrl = controller.ctrl
    start = time.perf_counter()
    N = s.n_steps
    dtype = jnp.result_type(params.plant.p, scenario.f0)
    w = stage_inputs(scenario, jnp.arange(N + 1, dtype=jnp.int32), s, dtype)
    t, f_ref, f_ref_rate = (np.asarray(w[k][:, 0, 0], float) for k in ("t", "f_ref", "f_ref_rate"))
    delta = np.asarray(w["delta"])
    noise = np.zeros(N + 1) if noise is None else np.asarray(noise, float).reshape(N + 1)
    m = prepare(params)
    z0 = np.asarray(init(params, scenario, s).z)
    n_x = z0.size - 7
    plant = jax.jit(functools.partial(_plant, settings=s, n_x=n_x))
    zp = np.concatenate([z0[:3], z0[7:]])
    st = controller.init()
    f, y = np.empty(N + 1), np.empty(N + 1)
    states, v_c = np.empty((N + 1, len(STATE_FIELDS))), np.empty(N + 1)
    for k in range(N + 1):
        f[k] = zp[0]
        y[k] = zp[0] + noise[k]
        states[k] = controller.values(st)
        v_c[k] = controller.step(st, y[k], f_ref[k], f_ref_rate[k])
        if k < N:
            zp[2] = states[k, 0]  # the plant's voltage starts from the controller's u_k
            zp = np.array(plant(m, zp.astype(dtype), jnp.asarray(v_c[k], dtype), delta[k]))
    cdt = jnp.asarray(ctrl.init.u).dtype
    cs = ControllerState(*(jnp.asarray(states[:, i], cdt) for i in range(len(STATE_FIELDS))))
    ins = [jnp.asarray(a, cdt) for a in (y, f_ref, f_ref_rate)]
    new, v_jax = _step_batch(ctrl.params, cs, *ins)
    eps = EPS[ctrl.precision]
    tol = v_tolerance(ctrl.params, cs, *ins, eps)
    dev_x, worst_x, idx = 0.0, 0.0, np.zeros(0, int)
    if state_rows > 0 and N > 0:
        idx = np.unique(np.linspace(0, N - 1, min(state_rows, N)).round().astype(int))
        pick = lambda a: jnp.asarray(a)[idx]  # noqa: E731
        tol_x = step_tolerance(ctrl.params, jax.tree.map(pick, cs), *map(pick, ins), eps)
        for i, fld in enumerate(STATE_FIELDS[:-1]):  # the last, v, is v_k: compared above
            d = np.abs(states[idx + 1, i] - np.asarray(getattr(new, fld), float)[idx])
            dev_x, worst_x = max(dev_x, float(d.max())), max(worst_x, _worst(d, tol_x[:, i]))
    wall = time.perf_counter() - start
    loop = simulate(params, scenario, s.replace(save=("f", "u_dot")), noise=jnp.asarray(noise, dtype),
                    check=False)  # fmt: skip
    return SILResult(
        precision=ctrl.precision, t=t, f=f, f_ref=f_ref, e=f - f_ref, u=states[:, 0], v_c=v_c,
        v_jax=np.asarray(v_jax, float), tol_v=tol, f_loop=np.asarray(loop["f"], float),
        v_loop=np.asarray(loop["u_dot"], float), l=float(params.controller.l),
        state_max_deviation=dev_x, state_worst_ratio=worst_x, state_rows=int(idx.size),
        wall_time_s=wall,
    )  # fmt: skip


# --------------------------------------------------------------------------------------------
# Timing one step


_HARNESS = r"""#include <stdio.h>
#include <time.h>

#include "piezo_controller.h"

static const piezo_real IN[@N@][3] = {
@ROWS@};

int main(void)
{
    piezo_ctrl_state s;
    volatile piezo_real sink = 0;
    long r, k, steps = 0;
    clock_t a, b;
    a = clock();
    for (r = 0; r < @REPS@; ++r) {
        piezo_ctrl_init(&s);
        for (k = 0; k < @N@; ++k) {
            sink += piezo_ctrl_step(&s, IN[k][0], IN[k][1], IN[k][2]);
            ++steps;
        }
    }
    b = clock();
    printf("ns_per_step = %.6g\n", 1e9 * (double)(b - a) / CLOCKS_PER_SEC / (double)steps);
    return sink != sink;
}
"""


def time_c_step(ctrl: ControllerC, inputs, *, steps: int = 2_000_000, cc: str | None = None,
                flags=("-std=c99", "-O2")) -> float:  # fmt: skip
    """Nanoseconds per ``piezo_ctrl_step`` of ``ctrl`` compiled with ``flags`` on this machine:
    a C loop over ``inputs`` (rows of y, f_ref, f_ref_rate, e.g. a run's), from
    ``piezo_ctrl_init`` again after each pass, ``steps`` steps in all (CPU time, ``clock``)."""
    cc = cc or find_cc()
    if cc is None:
        raise FileNotFoundError("no C compiler found (set CC or install cc)")
    rows = np.asarray(inputs, float).reshape(-1, 3)
    lit = (lambda x: f"{float(np.float32(x))!r}f") if ctrl.real == "float" else repr  # noqa: E731
    body = "".join(f"    {{{', '.join(lit(float(x)) for x in r)}}},\n" for r in rows)
    text = (_HARNESS.replace("@N@", str(len(rows))).replace("@ROWS@", body)
            .replace("@REPS@", str(max(1, steps // len(rows)))))  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="piezojax-time-") as tmp:
        d = pathlib.Path(tmp)
        (d / "piezo_controller.h").write_text(ctrl.header)
        (d / "piezo_controller.c").write_text(ctrl.source)
        (d / "bench.c").write_text(text)
        exe = d / "bench"
        cmd = [cc, *flags, "-o", str(exe), str(d / "bench.c"), str(d / "piezo_controller.c"), "-lm"]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode:
            raise CompileError(f"{' '.join(cmd)} failed:\n{r.stdout}{r.stderr}")
        out = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout
    return float(out.split("=")[1])


def time_jax_step(ctrl: ControllerC, inputs, *, calls: int = 2000, repeat: int = 5) -> dict:
    """Nanoseconds per step of the JAX ``controller_step`` at ``ctrl``'s precision, batch 1:
    ``per_call_ns``, the jitted step called from Python once per sample (its state fed back,
    the result awaited), and ``in_scan_ns``, amortised inside one ``lax.scan`` over the
    ``inputs`` (``vectors.controller_run``); the best of ``repeat`` runs."""
    cdt = jnp.asarray(ctrl.init.u).dtype
    rows = jnp.asarray(np.asarray(inputs, float).reshape(-1, 3), cdt)
    step = jax.jit(controller_step)
    cs = ctrl.init
    jax.block_until_ready(step(ctrl.params, cs, *rows[0]))
    host = [tuple(map(jnp.asarray, r)) for r in np.asarray(rows)[:calls]]
    best_call = np.inf
    for _ in range(repeat):
        cs, t0 = ctrl.init, time.perf_counter()
        for r in host:
            cs, v = step(ctrl.params, cs, *r)
            v.block_until_ready()
        best_call = min(best_call, (time.perf_counter() - t0) / len(host))
    cols = (rows[:, 0], rows[:, 1], rows[:, 2])
    jax.block_until_ready(controller_run(ctrl.params, ctrl.init, *cols))
    best_scan = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(controller_run(ctrl.params, ctrl.init, *cols))
        best_scan = min(best_scan, (time.perf_counter() - t0) / rows.shape[0])
    return dict(per_call_ns=1e9 * best_call, in_scan_ns=1e9 * best_scan)


__all__ = ["CController", "SILResult", "build", "run_sil", "time_c_step", "time_jax_step"]
