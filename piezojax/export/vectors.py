r"""Test vectors of an exported controller and the tolerance they are checked to (issue 21 §3-4).

``make_vectors(config, ctrl)`` runs the configuration's own held sampled loop
(``sim.run.simulate`` with ``measurement = "held"``) for its first ``rows`` samples, takes the
inputs the controller read there ($y_k = f(t_k)$, $f^d(t_k)$, $f^{d\prime}(t_k)$) and runs
``controller_step`` on them at the export's precision (a ``lax.scan`` from the initial state):
each row holds the inputs, the state before the step, the expected $v_k$ and the state after.

**Tolerance.** ``check.c`` loads a row's state, steps once and compares. C (libm) and XLA differ
only by the last bits of each operation (``export.rounding``): to first order
$|v_C - v_{XLA}| \le U \varepsilon S$ with $U$ = ``rounding.ULPS``, $\varepsilon$ the machine
epsilon of the precision (``EPS``) and $S = \sum_k |t_k\,\partial v/\partial t_k|$ the
condition number of $v$ with respect to every intermediate $t_k$ of the step, at that row
(``rounding.sensitivity``, evaluated in float64). $v_k$ is computed before the substeps and
depends on none of their intermediates, so its $S$ is that of the same step with zero substeps
(``v_tolerance``: cheap at every row); the state after the step depends on all of them, and its
bound (``step_tolerance``, forward mode over every intermediate) is computed on ``state_rows``
rows spread over the run (``nan`` elsewhere: not checked). A free run of the C from
``piezo_ctrl_init`` over the same inputs is reported, not bounded: its rounding accumulates
through the controller's own integrators.
"""

from __future__ import annotations

import dataclasses
import io

import jax
import jax.numpy as jnp
import numpy as np

from piezojax.export import rounding
from piezojax.sim.digital import STATE_FIELDS, ControllerState, controller_step
from piezojax.sim.run import simulate

#: Rows of ``test_vectors.csv`` at most (consecutive samples from t = 0).
MAX_ROWS = 1000
#: Rows on which the state after one step is checked (spread over the run).
STATE_ROWS = 16
#: Machine epsilon of each precision.
EPS = {"float64": 2.0**-52, "float32": 2.0**-23}
_STATE_COLS = tuple("v_prev" if f == "v" else f for f in STATE_FIELDS)
#: The state after a step, as checked (its v equals the v column).
NEXT_FIELDS = tuple(f for f in STATE_FIELDS if f != "v")
#: The columns of ``test_vectors.csv``, in order.
COLUMNS = ("k", "t", "y", "f_ref", "f_ref_rate", *_STATE_COLS, "v", "tol_v",
           *(f"{f}_next" for f in NEXT_FIELDS), *(f"tol_{f}_next" for f in NEXT_FIELDS))  # fmt: skip


def _wide():
    return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32


def _batch(cp, cs: ControllerState, y, f_ref, f_ref_rate):
    """The arguments of ``controller_step`` for a batch of rows, in float64 (``cp`` repeated)."""
    w = _wide()
    ys = [jnp.asarray(np.asarray(a), w) for a in (y, f_ref, f_ref_rate)]
    n = ys[0].shape[0]
    cpw = jax.tree.map(lambda a: jnp.broadcast_to(jnp.asarray(a, w), (n, *jnp.shape(a))), cp)
    csw = jax.tree.map(lambda a: jnp.asarray(np.asarray(a), w), cs)
    return (cpw, csw, *ys)


def _example(batch):
    return jax.tree.map(lambda a: a[0], batch)


def v_tolerance(cp, cs: ControllerState, y, f_ref, f_ref_rate, eps: float) -> np.ndarray:
    """``ULPS * eps * S`` of $v_k$ for a batch of rows (``cs``'s leaves and the inputs with a
    leading axis): the step with zero substeps, whose v is the same (module docstring)."""
    cp0 = dataclasses.replace(cp, substeps=0)
    batch = _batch(cp0, cs, y, f_ref, f_ref_rate)
    tol = rounding.tolerance(lambda *a: controller_step(*a)[1], _example(batch), eps)
    return tol(batch)[:, 0]


def step_tolerance(cp, cs: ControllerState, y, f_ref, f_ref_rate, eps: float) -> np.ndarray:
    """``ULPS * eps * S`` of every output of one step (the new state's ``STATE_FIELDS``, then
    v), shape (rows, 7), for a batch of rows."""
    batch = _batch(cp, cs, y, f_ref, f_ref_rate)
    return rounding.tolerance(controller_step, _example(batch), eps)(batch)


@jax.jit
def controller_run(cp, cs0: ControllerState, y, f_ref, f_ref_rate):
    """``controller_step`` iterated from ``cs0`` on the rows of inputs: ``(states before each
    step, v, state after the last)``."""

    def body(cs, x):
        new, v = controller_step(cp, cs, *x)
        return new, (cs, v)

    end, (before, v) = jax.lax.scan(body, cs0, (y, f_ref, f_ref_rate))
    return before, v, end


def make_vectors(config, ctrl, *, rows: int = MAX_ROWS, state_rows: int = STATE_ROWS) -> dict:
    """The columns (``COLUMNS``: NumPy arrays) of the test vectors of ``config``'s held loop
    for the controller ``ctrl`` (``controller.ControllerC``: its precision, params and initial
    state), its first ``rows`` samples (at least 2)."""
    s = config.settings
    n = min(s.n_steps, max(int(rows), 2) - 1)
    short = s.replace(t_end=n * s.period, save=("t", "f", "f_ref", "f_ref_rate"))
    traj = simulate(config.params, config.scenario, short)
    dtype = jnp.asarray(ctrl.init.u).dtype
    ins = [jnp.asarray(traj[k], dtype) for k in ("f", "f_ref", "f_ref_rate")]
    before, v, end = controller_run(ctrl.params, ctrl.init, *ins)
    eps = EPS[ctrl.precision]
    col = {"k": np.arange(n + 1), "t": np.asarray(traj["t"], float)}
    col.update({k: np.asarray(a, float) for k, a in zip(("y", "f_ref", "f_ref_rate"), ins,
                                                          strict=True)})  # fmt: skip
    col.update({c: np.asarray(getattr(before, f), float)
                for c, f in zip(_STATE_COLS, STATE_FIELDS, strict=True)})  # fmt: skip
    col["v"] = np.asarray(v, float)
    col["tol_v"] = v_tolerance(ctrl.params, before, *ins, eps)
    for f in NEXT_FIELDS:
        after = np.append(np.asarray(getattr(before, f))[1:], np.asarray(getattr(end, f)))
        col[f"{f}_next"] = after.astype(float)
        col[f"tol_{f}_next"] = np.full(n + 1, np.nan)
    if state_rows > 0:
        idx = np.unique(np.linspace(0, n, min(int(state_rows), n + 1)).round().astype(int))
        pick = lambda a: jnp.asarray(a)[idx]  # noqa: E731
        tol = step_tolerance(ctrl.params, jax.tree.map(pick, before), *map(pick, ins), eps)
        for i, f in enumerate(STATE_FIELDS):
            if f in NEXT_FIELDS:
                col[f"tol_{f}_next"][idx] = tol[:, i]
    return {c: col[c] for c in COLUMNS} | {"_precision": ctrl.precision}


def csv_text(vec: dict) -> str:
    """``test_vectors.csv``: a header line of ``COLUMNS``, then one row per sample, every
    floating value at full precision (``%.17g``: it reads back to the same double, and a float
    build's values are floats exactly)."""
    data = np.column_stack([np.asarray(vec[c], float) for c in COLUMNS])
    buf = io.StringIO()
    np.savetxt(buf, data, delimiter=",", header=",".join(COLUMNS), comments="",
               fmt=["%d"] + ["%.17g"] * (len(COLUMNS) - 1))  # fmt: skip
    return buf.getvalue()


def read_csv(text: str) -> dict:
    """The columns of a ``test_vectors.csv`` text (the inverse of ``csv_text``)."""
    lines = text.splitlines()
    if lines[0].split(",") != list(COLUMNS):
        raise ValueError(f"not a test_vectors.csv: its header is not {','.join(COLUMNS)}")
    data = np.loadtxt(lines[1:], delimiter=",", ndmin=2)
    return {c: data[:, i] for i, c in enumerate(COLUMNS)}


def summary(vec: dict) -> dict:
    """What ``export.json`` records of the test vectors."""
    checked = np.isfinite(vec[f"tol_{NEXT_FIELDS[0]}_next"])
    return dict(
        rows=int(len(vec["k"])), t_end=float(vec["t"][-1]), columns=list(COLUMNS),
        ulps=rounding.ULPS, eps=EPS[vec["_precision"]], max_tol_v=float(np.max(vec["tol_v"])),
        state_checked_rows=int(checked.sum()),
    )  # fmt: skip


__all__ = [
    "COLUMNS",
    "EPS",
    "MAX_ROWS",
    "NEXT_FIELDS",
    "STATE_ROWS",
    "controller_run",
    "csv_text",
    "read_csv",
    "step_tolerance",
    "summary",
    "make_vectors",
    "v_tolerance",
]
