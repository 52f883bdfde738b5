"""Build generated C with the system's compiler and call it from Python (ctypes), for the tests
that compare it with JAX (software in the loop).

``compile_shared(source, directory)`` compiles with the strict flags that the exported code must
pass (``STRICT_FLAGS``) into a shared library and loads it; ``struct_ctype`` mirrors a pytree's
C struct (``emit.struct_typedef``) as a ``ctypes.Structure``, ``to_struct`` / ``from_struct``
convert values.
"""

from __future__ import annotations

import ctypes
import os
import pathlib
import shutil
import subprocess

import jax
import numpy as np

from piezojax.export.emit import struct_layout

#: What the exported C compiles under without a warning (issue 21).
STRICT_FLAGS = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic")


class CompileError(RuntimeError):
    """The C compiler refused the source (its message attached)."""


def find_cc() -> str | None:
    """The C compiler: ``$CC`` if set, else ``cc``, ``gcc`` or ``clang`` on PATH; ``None`` if
    there is none."""
    if os.environ.get("CC"):
        return shutil.which(os.environ["CC"])
    return next((p for p in map(shutil.which, ("cc", "gcc", "clang")) if p), None)


def compile_shared(source: str, directory, *, name: str = "generated",
                   flags=STRICT_FLAGS, cc: str | None = None) -> ctypes.CDLL:  # fmt: skip
    """Write ``source`` to ``directory/name.c``, compile it with ``flags`` into
    ``directory/libname.so`` (``-shared -fPIC``, linked with ``-lm``) and load it.
    Raises ``CompileError`` with the compiler's output if it fails, ``FileNotFoundError`` if
    there is no compiler."""
    cc = cc or find_cc()
    if cc is None:
        raise FileNotFoundError("no C compiler found (set CC or install cc)")
    d = pathlib.Path(directory)
    c, so = d / f"{name}.c", d / f"lib{name}.so"
    c.write_text(source)
    cmd = [cc, *flags, "-shared", "-fPIC", "-o", str(so), str(c), "-lm"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise CompileError(f"{' '.join(cmd)} failed:\n{r.stdout}{r.stderr}")
    return ctypes.CDLL(str(so))


def c_scalar(dtype, real: str = "double"):
    """The ctypes type of one element of ``dtype`` in C code of precision ``real``."""
    dt = np.dtype(dtype)
    if dt.kind == "f":
        return ctypes.c_float if real == "float" else ctypes.c_double
    if dt.kind == "b":
        return ctypes.c_int
    table = {("i", 4): ctypes.c_int, ("i", 8): ctypes.c_longlong,
             ("u", 4): ctypes.c_uint, ("u", 8): ctypes.c_ulonglong}  # fmt: skip
    return table[(dt.kind, max(dt.itemsize, 4))]


def struct_ctype(tree, real: str = "double", name: str = "Struct") -> type[ctypes.Structure]:
    """A ``ctypes.Structure`` laid out as ``struct_typedef(tree, ...)``: nested structs for the
    pytree's nodes, flat arrays for array leaves."""
    nested: dict = {}
    for fields, shape, dtype in struct_layout(tree):
        node = nested
        for f in fields[:-1]:
            node = node.setdefault(f, {})
        n = int(np.prod(shape, dtype=int))
        scalar = c_scalar(dtype, real)
        node[fields[-1]] = scalar * n if shape else scalar

    def build(node, cname):
        members = [(f, build(v, f"{cname}_{f}") if isinstance(v, dict) else v)
                   for f, v in node.items()]  # fmt: skip
        return type(cname, (ctypes.Structure,), {"_fields_": members})

    return build(nested, name)


def _parent(obj, fields):
    for f in fields[:-1]:
        obj = getattr(obj, f)
    return obj


def to_struct(tree, ctype: type[ctypes.Structure]) -> ctypes.Structure:
    """A ``ctype`` instance holding the leaves of ``tree``."""
    out = ctype()
    for (fields, shape, _), leaf in zip(struct_layout(tree), jax.tree.leaves(tree), strict=True):
        parent, value = _parent(out, fields), np.asarray(leaf)
        if shape:
            getattr(parent, fields[-1])[:] = value.reshape(-1).tolist()
        else:
            setattr(parent, fields[-1], value.item())
    return out


def from_struct(obj: ctypes.Structure, like):
    """The pytree of the structure of ``like`` holding the values of ``obj`` (numpy arrays)."""
    leaves = []
    for (fields, shape, dtype), _ in zip(struct_layout(like), jax.tree.leaves(like), strict=True):
        v = getattr(_parent(obj, fields), fields[-1])
        leaves.append(np.array(list(v) if shape else v, dtype=dtype).reshape(shape))
    return jax.tree.unflatten(jax.tree.structure(like), leaves)


def bind(lib: ctypes.CDLL, cf):
    """The function ``cf`` (an ``emit.CFunction``) of the loaded ``lib`` as a Python callable
    with ``cf``'s arguments (the same pytrees, scalars and arrays as its example arguments),
    returning its outputs as ``fn`` does (numpy arrays; one output alone, several as a tuple)."""
    f = getattr(lib, cf.name)
    out_names = [leaves[0].expr for leaves in cf.outs]
    arg_types = [struct_ctype(a, cf.real, f"{cf.name}_arg{i}") if _is_tree(a) else None
                 for i, a in enumerate(cf.arg_shapes)]  # fmt: skip

    def call(*args):
        c_args, structs, outputs = [], {}, []
        for i, (a, shape, ctype) in enumerate(zip(args, cf.arg_shapes, arg_types, strict=True)):
            if ctype is not None:
                structs[i] = to_struct(a, ctype)
                c_args.append(ctypes.byref(structs[i]))
            else:
                scalar = c_scalar(shape.dtype, cf.real)
                v = np.asarray(a).reshape(-1).tolist()
                c_args.append((scalar * len(v))(*v) if shape.shape else scalar(v[0]))
        restype = None
        for k, (tree, leaves) in enumerate(zip(cf.out_shapes, cf.outs, strict=True)):
            in_place = [i for i, leaves_in in enumerate(cf.args)
                        if leaves_in and leaves_in[0].expr == leaves[0].expr]  # fmt: skip
            if in_place:
                outputs.append(("struct", structs[in_place[0]], tree))
            elif leaves[0].expr == "return":
                restype = c_scalar(tree.dtype, cf.real)
                outputs.append(("return", None, tree))
            elif _is_tree(tree):
                obj = struct_ctype(tree, cf.real, f"{cf.name}_out{k}")()
                c_args.append(ctypes.byref(obj))
                outputs.append(("struct", obj, tree))
            else:
                n = int(np.prod(tree.shape, dtype=int))
                buf = (c_scalar(tree.dtype, cf.real) * max(n, 1))()
                c_args.append(buf)
                outputs.append(("array", buf, tree))
        f.restype = restype
        ret = f(*c_args)
        values = []
        for kind, obj, tree in outputs:
            if kind == "struct":
                values.append(from_struct(obj, tree))
            elif kind == "return":
                values.append(np.asarray(ret, dtype=tree.dtype))
            else:
                n = int(np.prod(tree.shape, dtype=int))
                values.append(np.array(obj[:n], dtype=tree.dtype).reshape(tree.shape))
        return values[0] if len(out_names) == 1 else tuple(values)

    return call


def _is_tree(tree) -> bool:
    layout = struct_layout(tree)
    return not (len(layout) == 1 and not layout[0][0])


__all__ = [
    "STRICT_FLAGS",
    "bind",
    "CompileError",
    "c_scalar",
    "compile_shared",
    "find_cc",
    "from_struct",
    "struct_ctype",
    "struct_layout",
    "to_struct",
]
