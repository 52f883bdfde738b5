r"""C99 from a jaxpr: a JAX function of scalars and small static arrays as a C function (issue 21).

``emit_function(fn, example_args, name=..., arg_names=..., out_names=...)`` traces
``jax.make_jaxpr(fn)(*example_args)`` and writes a C function that computes the same outputs:
one ``const`` local per scalar operation, ``for`` loops for ``lax.scan`` (and ``fori_loop``),
no heap, no ``static``, no global state, no recursion, nothing but <math.h>. Arguments that are
pytrees become structs whose fields follow the pytree (``p->gains.k1``); ``struct_typedef``
writes them. ``emit_statements`` is the lower level: the statements alone, with the inputs read
from and the outputs written to any C expressions (a state struct, a const parameter struct).

Precision: ``real = "double"`` or ``"float"`` is the C type of every floating value (the
jaxpr's float dtypes all become it, so trace at the precision you export); with ``"float"`` the
code calls ``tanhf``, ``expf``, ... and writes ``1.5f`` literals, so it does no double
arithmetic. Literals are the shortest decimals that round-trip.

What may differ from XLA, besides the last bits of the elementary functions: ``max``/``min`` are
``fmax``/``fmin`` (the other operand, not NaN, when one operand is NaN); ``cond`` evaluates
every branch, then selects; integer overflow is undefined in C. The supported primitives are
``supported_primitives()``; any other raises ``ExportError`` naming it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence

import jax
import numpy as np

from piezojax.export._c import CTypes, ExportError, check_identifier, render
from piezojax.export._lower import lower, supported_primitives
from piezojax.export.flops import count_flops


@dataclasses.dataclass(frozen=True)
class CLeaf:
    """One leaf of an argument or output: its pytree ``path`` (``.gains.k1``; ``""`` for a plain
    array), the C ``expr`` that reads or writes it (for an array, the base: elements
    ``expr[k]``, row-major), its ``shape`` and ``dtype``."""

    path: str
    expr: str
    shape: tuple[int, ...]
    dtype: np.dtype


@dataclasses.dataclass(frozen=True)
class CBody:
    """Statements of C: ``text`` (indented lines), ``used`` (for each input leaf, whether the
    code reads it) and ``primitives`` (each primitive met, with how often it occurs)."""

    text: str
    used: tuple[bool, ...]
    primitives: dict[str, int]


@dataclasses.dataclass(frozen=True)
class CFunction:
    """A generated C function: ``typedefs`` (the structs of its pytree arguments), its
    ``prototype`` (no semicolon), its ``definition``; ``source`` is a whole translation unit.
    ``args`` and ``outs`` hold the leaves of each argument and output, ``primitives`` the
    primitives met, ``flops`` the count of ``flops.count_flops`` (``None`` with a ``while``
    loop), ``jaxpr`` the traced jaxpr; ``arg_shapes`` and ``out_shapes`` the pytrees of
    ``jax.ShapeDtypeStruct`` of the arguments and outputs."""

    name: str
    real: str
    real_type: str
    typedefs: str
    prototype: str
    definition: str
    args: tuple[tuple[CLeaf, ...], ...]
    outs: tuple[tuple[CLeaf, ...], ...]
    primitives: dict[str, int]
    flops: int | None
    jaxpr: object
    arg_shapes: tuple = ()
    out_shapes: tuple = ()

    @property
    def source(self) -> str:
        return "#include <math.h>\n\n" + self.typedefs + self.definition


def _key_name(key) -> str:
    for attr in ("name", "key", "idx"):
        if hasattr(key, attr):
            v = getattr(key, attr)
            return f"_{v}" if isinstance(v, int) else str(v)
    raise ExportError(f"cannot name the pytree key {key!r} as a C field")


def struct_layout(tree) -> list[tuple[tuple[str, ...], tuple[int, ...], np.dtype]]:
    """For each leaf of ``tree``, in flattening order: its C field names from the root (empty
    for a tree that is one array), its shape and dtype."""
    out = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        fields = tuple(check_identifier(_key_name(k), "field") for k in path)
        dtype = leaf.dtype if hasattr(leaf, "dtype") else np.asarray(leaf).dtype
        out.append((fields, tuple(np.shape(leaf)), np.dtype(dtype)))
    return out


def leaf_exprs(tree, prefix: str, *, pointer: bool = True) -> list[str]:
    """The C expression of each leaf of ``tree`` held in a struct named ``prefix``:
    ``prefix->model.a1`` (``pointer``) or ``prefix.model.a1``; ``prefix`` for a tree that is
    one array."""
    sep = "->" if pointer else "."
    return [prefix + (sep + ".".join(f) if f else "") for f, _, _ in struct_layout(tree)]


def struct_typedef(tree, type_name: str, *, real: str = "double", real_type: str | None = None,
                   indent: str = "    ") -> str:  # fmt: skip
    """``typedef struct { ... } type_name;`` with one field per leaf of ``tree``, nested as the
    pytree is (``struct { double a1; ... } model;``); an array leaf is a flat C array."""
    types = CTypes(real, real_type or "")
    check_identifier(type_name, "type name")
    nested: dict = {}
    for fields, shape, dtype in struct_layout(tree):
        if not fields:
            raise ExportError("a struct needs a pytree of named leaves, not one array")
        node = nested
        for f in fields[:-1]:
            node = node.setdefault(f, {})
        node[fields[-1]] = (shape, dtype)

    def members(node, level):
        pad, lines = indent * level, []
        for field, v in node.items():
            if isinstance(v, dict):
                lines += [f"{pad}struct {{", *members(v, level + 1), f"{pad}}} {field};"]
            else:
                shape, dtype = v
                n = int(np.prod(shape, dtype=int))
                dims = f"[{n}]" if shape else ""
                lines.append(f"{pad}{types.ctype(dtype)} {field}{dims};")
        return lines

    return "\n".join(["typedef struct {", *members(nested, 1), f"}} {type_name};", ""])


def emit_statements(closed, inputs: Sequence[str], outputs: Sequence[str | None], *,
                    real: str = "double", real_type: str | None = None, indent: str = "    ",
                    level: int = 1) -> CBody:  # fmt: skip
    """The C statements that compute the closed jaxpr ``closed`` (``jax.make_jaxpr(f)(*args)``).

    ``inputs``: one C expression per input leaf (in ``jax.tree.leaves`` order), which the code
    reads; for an array leaf, a base ``b`` whose elements are ``b[k]`` (row-major).
    ``outputs``: one lvalue (or array base) per output leaf, written after everything is
    computed, so an output may alias an input (a state updated in place); ``None`` for one
    scalar output that the statements ``return`` last.
    """
    types = CTypes(real, real_type or "")
    stmts, read, seen = lower(closed, list(inputs), list(outputs), types)
    used = []
    for v, expr in zip(closed.jaxpr.invars, inputs, strict=True):
        n = int(np.prod(v.aval.shape, dtype=int))
        atoms = [expr] if not v.aval.shape else [f"{expr}[{k}]" for k in range(n)]
        used.append(any(a in read for a in atoms))
    text = "\n".join(render(stmts, indent, level))
    return CBody(text=text + "\n" if text else "", used=tuple(used), primitives=seen)


def _shapes(tree):
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), jax.numpy.result_type(a)), tree)


def _flops(closed) -> int | None:
    try:
        return count_flops(closed)
    except ExportError:  # a while loop: no static trip count
        return None


def _plain(layout) -> bool:
    return len(layout) == 1 and not layout[0][0]


def emit_function(fn: Callable, example_args: Sequence, *, name: str, arg_names: Sequence[str],
                  out_names: Sequence[str], real: str = "double", real_type: str | None = None,
                  returns: str | None = None,
                  type_names: Mapping[str, str] | None = None) -> CFunction:  # fmt: skip
    """``fn(*example_args)`` as the C function ``name``.

    Each argument ``arg_names[i]`` is a parameter: a scalar by value (``double y``), an array
    as ``const double *k`` (elements ``k[j]``, row-major), a pytree as ``const T *p`` with ``T``
    from ``struct_typedef`` (``type_names[arg]``, default ``{name}_{arg}_t``). Each output
    (``fn`` returns a tuple of ``len(out_names)``, or one value for one name) is written
    through a pointer ``double *v`` / ``T *s``; an output named as a pytree argument is written
    back into that argument (its pointer then not ``const``: a state updated in place); the
    output named ``returns`` (a scalar) is the C function's return value instead.
    """
    types = CTypes(real, real_type or "")
    type_names = dict(type_names or {})
    check_identifier(name, "function name")
    if len(set(arg_names)) != len(arg_names) or len(set(out_names)) != len(out_names):
        raise ValueError(f"argument and output names must be unique, got {arg_names}, {out_names}")
    if len(arg_names) != len(example_args):
        raise ValueError(f"{len(example_args)} example arguments but {len(arg_names)} names")
    if returns is not None and returns not in out_names:
        raise ValueError(f"returns = {returns!r} is not one of the outputs {tuple(out_names)}")
    for n in [*arg_names, *out_names]:
        check_identifier(n, "argument name")
    closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(*example_args)
    out_trees = [out_shape] if len(out_names) == 1 else list(out_shape)
    if len(out_trees) != len(out_names):
        raise ValueError(f"fn returns {len(out_trees)} outputs but {len(out_names)} names")

    typedefs, params, arg_leaves, in_exprs = [], [], [], []
    in_place = {n for n in out_names if n in arg_names}
    avals = iter(closed.jaxpr.invars)
    for arg, an in zip(example_args, arg_names, strict=True):
        layout = struct_layout(arg)
        leaf_avals = [next(avals).aval for _ in layout]
        if _plain(layout):
            if an in in_place:
                raise ValueError(f"output {an!r}: only a pytree argument can be updated in place")
            ct = types.ctype(leaf_avals[0].dtype)
            params.append(f"{ct} {an}" if not leaf_avals[0].shape else f"const {ct} *{an}")
            exprs = [an]
        else:
            tname = type_names.get(an, f"{name}_{an}_t")
            typedefs.append(struct_typedef(arg, tname, real=real, real_type=real_type))
            params.append(f"{'' if an in in_place else 'const '}{tname} *{an}")
            exprs = leaf_exprs(arg, an)
        in_exprs += exprs
        arg_leaves.append(tuple(CLeaf(jax.tree_util.keystr(p), e, tuple(a.shape), np.dtype(a.dtype))
                                for (p, _), e, a in zip(jax.tree_util.tree_flatten_with_path(arg)[0],
                                                        exprs, leaf_avals, strict=True)))  # fmt: skip

    out_exprs, out_leaves, ret_type = [], [], "void"
    for tree, on in zip(out_trees, out_names, strict=True):
        layout = struct_layout(tree)
        if on in in_place:
            arg = example_args[list(arg_names).index(on)]
            if jax.tree.structure(arg) != jax.tree.structure(tree) or [
                (s, d) for _, s, d in struct_layout(arg)
            ] != [(s, d) for _, s, d in layout]:
                raise ValueError(f"output {on!r} does not have the shape of argument {on!r}")
            exprs = leaf_exprs(tree, on)
        elif on == returns:
            if not _plain(layout) or layout[0][1]:
                raise ValueError(f"returns = {on!r} must name a scalar output")
            ret_type, exprs = types.ctype(layout[0][2]), [None]
        elif _plain(layout):
            params.append(f"{types.ctype(layout[0][2])} *{on}")
            exprs = [f"*{on}" if not layout[0][1] else on]
        else:
            tname = type_names.get(on, f"{name}_{on}_t")
            typedefs.append(struct_typedef(tree, tname, real=real, real_type=real_type))
            params.append(f"{tname} *{on}")
            exprs = leaf_exprs(tree, on)
        out_exprs += exprs
        paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]
        out_leaves.append(tuple(CLeaf(p, e if e is not None else "return", s, d)
                                for p, e, (_, s, d) in zip(paths, exprs, layout, strict=True)))  # fmt: skip

    body = emit_statements(closed, in_exprs, out_exprs, real=real, real_type=real_type)
    used = iter(body.used)
    voids = []
    for an, leaves in zip(arg_names, arg_leaves, strict=True):
        if not any([next(used) for _ in leaves]) and an not in in_place:
            voids.append(f"    (void){an};\n")
    prototype = f"{ret_type} {name}({', '.join(params) or 'void'})"
    definition = (f"/* Generated from the jaxpr of {getattr(fn, '__name__', 'a function')}. */\n"
                  f"{prototype}\n{{\n{''.join(voids)}{body.text}}}\n")  # fmt: skip
    return CFunction(
        name=name, real=real, real_type=types.real_type, typedefs="\n".join(typedefs) +
        ("\n" if typedefs else ""), prototype=prototype, definition=definition,
        args=tuple(arg_leaves), outs=tuple(out_leaves), primitives=body.primitives,
        flops=_flops(closed), jaxpr=closed, arg_shapes=tuple(_shapes(a) for a in example_args),
        out_shapes=tuple(out_trees),
    )  # fmt: skip


__all__ = [
    "CBody",
    "CFunction",
    "CLeaf",
    "ExportError",
    "emit_function",
    "emit_statements",
    "leaf_exprs",
    "struct_layout",
    "struct_typedef",
    "supported_primitives",
]
