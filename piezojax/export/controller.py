r"""The digital controller of a configuration as dependency-free C99 (``piezojax export``).

``controller_c(cp, cs0, precision)`` writes ``piezo_controller.h`` and ``piezo_controller.c``
from the jaxpr of ``sim.digital.controller_step`` (``emit.emit_statements``: the C cannot
drift from the simulator) with the API

.. code-block:: c

    void piezo_ctrl_init(piezo_ctrl_state *s);
    piezo_real piezo_ctrl_step(piezo_ctrl_state *s, piezo_real y, piezo_real f_ref,
                               piezo_real f_ref_rate);
    piezo_real piezo_ctrl_voltage(const piezo_ctrl_state *s);

``piezo_real`` is ``double`` ("float64") or ``float`` ("float32"). Every value the step reads
is a ``#define`` of the header, named after SPEC's symbols: ``PIEZO_MODEL_a1`` ...
``PIEZO_MODEL_Gamma`` (the model the observer and the law assume, SPEC §1-2),
``PIEZO_OBSERVER_K1`` ... ``K3`` (SPEC §2), ``PIEZO_GAIN_l``, ``PIEZO_GAIN_k1``, ... (SPEC §3),
``PIEZO_INIT_*`` (the initial state), with ``PIEZO_TS``, ``PIEZO_DT``, ``PIEZO_SUBSTEPS``,
``PIEZO_METHOD``, ``PIEZO_LAW``, ``PIEZO_FEEDBACK`` and ``PIEZO_PRECISION_FLOAT32``. No heap, no
mutable global, no recursion, nothing but <math.h>.

``export_controller(config, precision)`` adds what ``piezojax export`` writes beside them: the
test vectors of the configuration's own held sampled loop (``vectors``), ``check.c`` that replays
them and a README (``piezojax.export._files``), and the ``info`` of ``export.json``.
"""

from __future__ import annotations

import ctypes
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from piezojax import __version__
from piezojax.export import _files, vectors
from piezojax.export._c import CTypes
from piezojax.export.compiler import struct_ctype
from piezojax.export.emit import emit_statements, leaf_exprs, struct_layout, struct_typedef
from piezojax.export.flops import flop_counts
from piezojax.sim.digital import (
    DIGITAL_KINDS,
    STATE_FIELDS,
    ControllerParams,
    ControllerState,
    controller_init,
    controller_params,
    controller_step,
)

#: Export precisions: the C type of ``piezo_real`` and the dtype the jaxpr is traced at.
PRECISIONS = {"float64": ("double", jnp.float64), "float32": ("float", jnp.float32)}
#: The files of ``piezojax export`` besides ``export.json`` and ``config.toml``.
FILES = (
    "piezo_controller.h",
    "piezo_controller.c",
    "check.c",
    "test_vectors.csv",
    "README.md",
    "qemu_startup.c",
    "qemu_mps2.ld",
)
#: The macro prefix of each part of ``ControllerParams``.
_PREFIX = {"model": "PIEZO_MODEL_", "K": "PIEZO_OBSERVER_K", "gains": "PIEZO_GAIN_"}
_WHAT = {"model": "the model that the observer and the law assume (SPEC §1-2)",
         "K": "the observer gain K = (K1, K2, K3) (SPEC §2)",
         "gains": "the gains of the law (SPEC §3)"}  # fmt: skip


def check_exportable(config) -> None:
    """Raise ``ValueError`` (one line, saying what to change) unless ``config``'s controller can
    run on firmware: a law that reads only the measurement (``DIGITAL_KINDS``), in the sampled
    mode with the held measurement (SPEC §5)."""
    kind, s = config.params.controller.kind, config.settings
    if kind not in DIGITAL_KINDS:
        raise ValueError(
            f"controller.kind = {kind!r} cannot be exported: it reads the true plant's h, h' and "
            f"delta, which firmware cannot measure; use one of {', '.join(DIGITAL_KINDS)}"
        )
    if s.mode != "sampled":
        raise ValueError(
            f"simulation.mode = {s.mode!r} cannot be exported: the paper mode's controller reads "
            "a plant signal (SPEC §3); set mode = 'sampled' with Ts and measurement = 'held'"
        )
    if s.measurement != "held":
        raise ValueError(
            f"simulation.measurement = {s.measurement!r} cannot be exported: its observer reads "
            "the force at every solver stage, which firmware cannot; set measurement = 'held' "
            "(SPEC §5)"
        )
    if s.max_delay:
        raise ValueError("a sensor delay buffer (max_delay > 0) cannot be exported")


def check_precision(precision: str) -> tuple[str, object]:
    """``(C type, dtype)`` of ``precision`` ("float64" | "float32"), else ``ValueError``."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    return PRECISIONS[precision]


@dataclasses.dataclass(frozen=True)
class ControllerC:
    """The generated controller: ``header`` and ``source`` (the texts of
    ``piezo_controller.h`` and ``.c``), the ``params`` and initial state ``init`` it was traced
    at (its precision), the header's ``macros`` (name -> value, in order; ``unused``: those the
    law does not read), ``flops`` per step counted from the jaxpr (``flop_counts`` by
    primitive), ``state_bytes`` = sizeof(piezo_ctrl_state), the ``primitives`` met and the
    traced ``jaxpr`` of one step."""

    precision: str
    real: str
    header: str
    source: str
    params: ControllerParams
    init: ControllerState
    macros: dict
    unused: frozenset
    flops: int
    flop_counts: dict
    state_bytes: int
    primitives: dict
    jaxpr: object


def param_macros(cp: ControllerParams) -> list[str]:
    """The macro name of each scalar of ``cp``'s leaves, in ``jax.tree.leaves`` order (an
    array leaf's elements row-major): ``PIEZO_MODEL_a1``, ``PIEZO_OBSERVER_K1``, ..."""
    names = []
    for fields, shape, _ in struct_layout(cp):
        if fields[0] == "K":
            names += [f"{_PREFIX['K']}{i + 1}" for i in range(int(np.prod(shape, dtype=int)))]
        else:
            names.append(_PREFIX[fields[0]] + "_".join(fields[1:]))
    return names


def _step_of_scalars(cp: ControllerParams):
    """``controller_step`` with ``cp``'s leaves given as a list of scalars (so that each one is
    an input of its own, a named macro of the C)."""
    leaves, treedef = jax.tree.flatten(cp)
    shapes = [np.shape(a) for a in leaves]

    def step(scalars, cs, y, f_ref, f_ref_rate):
        it, parts = iter(scalars), []
        for shape in shapes:
            xs = [next(it) for _ in range(int(np.prod(shape, dtype=int)))]
            parts.append(jnp.stack(xs).reshape(shape) if shape else xs[0])
        return controller_step(jax.tree.unflatten(treedef, parts), cs, y, f_ref, f_ref_rate)

    scalars = [jnp.asarray(x) for a in leaves for x in jnp.ravel(a)]
    return step, scalars


def _define(name: str, value: str, comment: str = "") -> str:
    return f"#define {name} {value}" + (f"  /* {comment} */" if comment else "")


def controller_c(cp: ControllerParams, cs0: ControllerState, precision: str = "float64", *,
                 title: str = "") -> ControllerC:  # fmt: skip
    """``piezo_controller.h`` and ``.c`` of the controller ``cp`` started at ``cs0``, traced at
    ``precision`` (the leaves of both are cast to it). ``title`` is quoted in the files'
    first comment (the configuration they came from)."""
    real, dtype = check_precision(precision)
    cast = lambda t: jax.tree.map(lambda a: jnp.asarray(a, dtype), t)  # noqa: E731
    cp, cs0 = cast(cp), cast(cs0)
    types = CTypes(real, "piezo_real")
    step, scalars = _step_of_scalars(cp)
    z = jnp.zeros((), dtype)
    closed = jax.make_jaxpr(step)(scalars, cs0, z, z, z)
    names = param_macros(cp)
    state = leaf_exprs(cs0, "s")
    body = emit_statements(closed, [*names, *state, "y", "f_ref", "f_ref_rate"],
                           [*state, None], real=real, real_type="piezo_real")  # fmt: skip
    unused = frozenset(n for n, u in zip(names, body.used, strict=False) if not u)
    lit = lambda x: types.literal(np.asarray(x).item(), dtype)  # noqa: E731
    macros = dict(zip(names, (np.asarray(x).item() for x in scalars), strict=True))
    macros.update({f"PIEZO_INIT_{f}": np.asarray(getattr(cs0, f)).item() for f in STATE_FIELDS})
    g = cp.gains
    head = f" of {title}" if title else ""
    lines = [
        f"/* piezo_controller.h: the digital controller{head} (SPEC §5),",
        "   generated by `piezojax export` from the jaxpr of sim.digital.controller_step.",
        "   Regenerate, do not edit. */",
        "#ifndef PIEZO_CONTROLLER_H",
        "#define PIEZO_CONTROLLER_H",
        "",
        _define("PIEZO_PRECISION_FLOAT32", "1" if real == "float" else "0",
                "1: piezo_real is float, 0: double"),  # fmt: skip
        f"typedef {real} piezo_real;",
        "",
        _define("PIEZO_LAW", f'"{g.kind}"', "the control law (SPEC §3)"),
        _define("PIEZO_FEEDBACK", f'"{g.feedback}"', "e from the measured y or the estimate"),
        _define("PIEZO_TS", lit(cp.Ts), "the period Ts [s]: one piezo_ctrl_step per Ts"),
        _define("PIEZO_DT", lit(cp.dt), "the controller's integration substep [s]"),
        _define("PIEZO_SUBSTEPS", str(cp.substeps), "substeps per period, Ts = SUBSTEPS * DT"),
        _define("PIEZO_METHOD", f'"{cp.method}"', "the substeps' Runge-Kutta method"),
    ]  # fmt: skip
    part = None
    for n in names:
        p = next(k for k, v in _PREFIX.items() if n.startswith(v))
        if p != part:
            lines += ["", f"/* {_WHAT[p]} */"]
            part = p
        lines.append(_define(n, lit(macros[n]), "not read by this law" if n in unused else ""))
    lines += ["", "/* the state at t = 0: u [V], f_hat [mN], h_hat, delta_hat [mN/s], int_e [mN s], "
              "v = v_{-1} [V/s] */"]  # fmt: skip
    lines += [_define(f"PIEZO_INIT_{f}", lit(getattr(cs0, f))) for f in STATE_FIELDS]
    typedef = struct_typedef(cs0, "piezo_ctrl_state", real=real, real_type="piezo_real")
    lines += [
        "",
        "/* The controller's state, fixed size: the voltage u [V], the observer's f_hat [mN],",
        "   h_hat and delta_hat [mN/s], int_e = the integral of y - f_ref [mN s], and v, the",
        "   last v_k [V/s]. */",
        typedef.rstrip("\n"),
        "",
        "/* The state at t = 0 (the PIEZO_INIT_* values). */",
        "void piezo_ctrl_init(piezo_ctrl_state *s);",
        "/* One period: reads y = f(t_k) [mN] (the force sensor), f_ref = f^d(t_k) [mN] and",
        "   f_ref_rate = f^d'(t_k) [mN/s]; returns v_k = u' [V/s], to hold over [t_k, t_k + Ts],",
        "   and advances the state to t_k + Ts. */",
        "piezo_real piezo_ctrl_step(piezo_ctrl_state *s, piezo_real y, piezo_real f_ref,",
        "                           piezo_real f_ref_rate);",
        "/* The voltage u [V] after the last step (the voltage to apply at t_k + Ts). */",
        "piezo_real piezo_ctrl_voltage(const piezo_ctrl_state *s);",
        "",
        "#endif /* PIEZO_CONTROLLER_H */",
        "",
    ]
    header = "\n".join(lines)
    init = "".join(f"    s->{f} = PIEZO_INIT_{f};\n" for f in STATE_FIELDS)
    source = (
        f"/* piezo_controller.c: the digital controller{head} (SPEC §5),\n"
        "   generated by `piezojax export` from the jaxpr of sim.digital.controller_step.\n"
        "   Regenerate, do not edit. */\n"
        '#include <math.h>\n\n#include "piezo_controller.h"\n\n'
        f"void piezo_ctrl_init(piezo_ctrl_state *s)\n{{\n{init}}}\n\n"
        "piezo_real piezo_ctrl_step(piezo_ctrl_state *s, piezo_real y, piezo_real f_ref,\n"
        f"                           piezo_real f_ref_rate)\n{{\n{body.text}}}\n\n"
        "piezo_real piezo_ctrl_voltage(const piezo_ctrl_state *s)\n{\n    return s->u;\n}\n"
    )
    counts = flop_counts(closed)
    return ControllerC(
        precision=precision, real=real, header=header, source=source, params=cp, init=cs0,
        macros=macros, unused=unused, flops=sum(counts.values()), flop_counts=counts,
        state_bytes=ctypes.sizeof(struct_ctype(cs0, real)), primitives=body.primitives,
        jaxpr=closed,
    )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Export:
    """What ``piezojax export`` writes: ``files`` (name -> text, ``FILES``), ``info`` (the
    contents of ``export.json``), the ``controller`` and the test ``vectors`` (columns)."""

    files: dict
    info: dict
    controller: ControllerC
    vectors: dict


def export_controller(config, precision: str = "float64", *, rows: int = vectors.MAX_ROWS,
                      state_rows: int = vectors.STATE_ROWS, config_path: str = "",
                      config_sha256: str = "") -> Export:  # fmt: skip
    """The exported controller of ``config`` (a ``config.simulation.Config`` in the sampled
    mode with ``measurement = "held"``, ``check_exportable``) at ``precision``, with the test
    vectors of its own held loop (the first ``rows`` samples; the state after one step checked
    on ``state_rows`` of them, ``vectors.make_vectors``). ``config_path`` and ``config_sha256``
    are recorded in ``export.json`` and the files' comments."""
    check_exportable(config)
    check_precision(precision)
    s = config.settings
    title = config_path or "a configuration"
    ctrl = controller_c(controller_params(config.params, s),
                        controller_init(config.params, config.scenario, s), precision,
                        title=config_path)  # fmt: skip
    vec = vectors.make_vectors(config, ctrl, rows=rows, state_rows=state_rows)
    files = {
        "piezo_controller.h": ctrl.header,
        "piezo_controller.c": ctrl.source,
        "check.c": _files.check_c(ctrl, title),
        "test_vectors.csv": vectors.csv_text(vec),
        "README.md": _files.readme(ctrl, vec, title),
        "qemu_startup.c": _files.QEMU_STARTUP,
        "qemu_mps2.ld": _files.QEMU_LINKER_SCRIPT,
    }
    g = config.params.controller
    info = dict(
        command="export", config=config_path, config_sha256=config_sha256, precision=precision,
        c_type=ctrl.real, law=g.kind, feedback=g.feedback, Ts=s.period, dt=s.dt,
        substeps=s.substeps, method=s.method, flops_per_step=ctrl.flops,
        flops_by_primitive=ctrl.flop_counts, state_bytes=ctrl.state_bytes,
        state_fields=list(STATE_FIELDS), macros=ctrl.macros, unused_macros=sorted(ctrl.unused),
        test_vectors=vectors.summary(vec), files=sorted([*files, "export.json", "config.toml"]),
        piezojax_version=__version__, jax_version=jax.__version__,
    )  # fmt: skip
    if getattr(config, "fits", None):
        info["fits"] = config.fits
    return Export(files=files, info=info, controller=ctrl, vectors=vec)


__all__ = [
    "FILES",
    "PRECISIONS",
    "ControllerC",
    "Export",
    "check_exportable",
    "check_precision",
    "controller_c",
    "export_controller",
    "param_macros",
]
