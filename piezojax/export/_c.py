"""The C99 side of the emitter: types and literals, statements, dead-code removal, rendering.

A value of the jaxpr is held as a numpy array of *elements* of its shape: each element is either
a C *atom* (a ``str``: a local ``t12``, an input such as ``p->gains.k1`` or ``y``, an array
element ``t7[i3]``), safe to use as an operand of any C operator, or a Python number (a
constant, written as a C literal where it is used). Structural operations (slices, reshapes,
broadcasts) only rearrange elements; every arithmetic element becomes one ``const`` local.
"""

from __future__ import annotations

import dataclasses
import math
from collections import defaultdict

import numpy as np

#: The C99 keywords, which no field or argument name may be.
C_KEYWORDS = frozenset(
    "auto break case char const continue default do double else enum extern float for goto if "
    "inline int long register restrict return short signed sizeof static struct switch typedef "
    "union unsigned void volatile while _Bool _Complex _Imaginary".split()
)
REALS = ("double", "float")


class ExportError(ValueError):
    """What the C emitter cannot translate (an unsupported primitive, dtype or form), in one
    line that names it."""


def check_identifier(name: str, what: str) -> str:
    """``name`` if it is a C identifier that is not a keyword, else ``ExportError``."""
    if not (name.isidentifier() and name.isascii()) or name in C_KEYWORDS:
        raise ExportError(f"{what} {name!r} is not a valid C identifier")
    return name


@dataclasses.dataclass(frozen=True)
class CTypes:
    """How dtypes become C: every floating dtype is ``real`` ("double" or "float", declared as
    ``real_type``, e.g. a ``typedef`` name), bool is ``int`` (0 or 1), integers are ``int`` /
    ``long long`` (and unsigned). ``real = "float"`` uses the float functions of <math.h>
    (``tanhf``) and ``f``-suffixed literals, so a float build does no double arithmetic."""

    real: str = "double"
    real_type: str = ""

    def __post_init__(self):
        if self.real not in REALS:
            raise ValueError(f"real must be one of {REALS}, got {self.real!r}")
        object.__setattr__(self, "real_type", self.real_type or self.real)

    def ctype(self, dtype) -> str:
        dt = np.dtype(dtype)
        if dt.kind == "f":
            return self.real_type
        if dt.kind == "b":
            return "int"
        if dt.kind in "iu" and dt.itemsize <= 8:
            base = "int" if dt.itemsize <= 4 else "long long"
            return base if dt.kind == "i" else f"unsigned {base}"
        raise ExportError(f"dtype {dt} is not supported by the C emitter")

    def fn(self, name: str) -> str:
        """The <math.h> function ``name`` at this precision (``tanh`` or ``tanhf``)."""
        return name + ("f" if self.real == "float" else "")

    def literal(self, value, dtype) -> str:
        """``value`` as a C literal of ``dtype`` that round-trips (the shortest decimal that
        reads back to the same double, or float with suffix ``f``), parenthesised if negative."""
        dt = np.dtype(dtype)
        if dt.kind == "f":
            single = self.real == "float"
            with np.errstate(over="ignore"):  # a double beyond float's range is inf in float
                x = float(np.float32(value)) if single else float(value)
            if math.isnan(x):
                return "NAN" if single else "((double)NAN)"
            if math.isinf(x):
                s = ("-" if x < 0 else "") + ("HUGE_VALF" if single else "HUGE_VAL")
            else:
                s = str(np.float32(x)) + "f" if single else repr(x)
        elif dt.kind == "b":
            return "1" if bool(value) else "0"
        else:
            n = int(value)
            s = str(abs(n)) + ("LL" if dt.itemsize == 8 and abs(n) > 2**31 - 1 else "")
            s = ("-" if n < 0 else "") + s
            if dt.kind == "u":
                s += "U"
        return f"({s})" if s.startswith("-") else s


@dataclasses.dataclass
class Stmt:
    """One C statement (``text``, without indentation), or a loop (``text`` its header and
    ``body`` its statements). ``target`` is the local it defines or assigns (``None``: none),
    ``uses`` the names it reads; a ``root`` is kept whatever is read (an output's write, a
    loop's exit test)."""

    text: str
    target: str | None = None
    uses: frozenset = frozenset()
    body: list | None = None
    root: bool = False


def _walk(stmts):
    for s in stmts:
        yield s
        if s.body is not None:
            yield from _walk(s.body)


def prune(stmts: list[Stmt]) -> tuple[list[Stmt], set[str]]:
    """The statements that an output or a root depends on (mark and sweep, so that a loop carry
    read only by its own update goes too), and every name the kept statements read."""
    defs = defaultdict(list)
    stack = []
    for s in _walk(stmts):
        if s.body is not None:
            continue
        if s.root:
            stack.extend(s.uses)
        if s.target is not None:
            defs[s.target].append(s)
    live = set()
    while stack:
        name = stack.pop()
        if name in live:
            continue
        live.add(name)
        for d in defs.get(name, ()):
            stack.extend(d.uses)

    def sweep(block):
        kept = []
        for s in block:
            if s.body is not None:
                body = sweep(s.body)
                if body:
                    kept.append(dataclasses.replace(s, body=body))
            elif s.root or s.target in live:
                kept.append(s)
        return kept

    kept = sweep(stmts)
    read = {n for s in _walk(kept) for n in s.uses}
    return kept, read


def render(stmts: list[Stmt], indent: str = "    ", level: int = 1) -> list[str]:
    """The statements as lines of C, a loop's body one level deeper."""
    pad = indent * level
    lines = []
    for s in stmts:
        if s.body is None:
            lines.append(pad + s.text)
        else:
            lines.append(f"{pad}{s.text} {{")
            lines += render(s.body, indent, level + 1)
            lines.append(pad + "}")
    return lines


@dataclasses.dataclass
class CVal:
    """One jaxpr value: its elements (an object array of the value's shape) and dtype."""

    elems: np.ndarray
    dtype: np.dtype

    @property
    def shape(self) -> tuple[int, ...]:
        return self.elems.shape


def elements(values, shape) -> np.ndarray:
    """An object array of ``shape`` holding ``values`` (a flat sequence, row-major)."""
    out = np.empty(len(values), dtype=object)
    out[:] = list(values)
    return out.reshape(shape)


def constant(value, dtype) -> CVal:
    """A constant (a literal of the jaxpr or one of its consts) as elements."""
    a = np.asarray(value)
    return CVal(elements([x.item() for x in a.reshape(-1)], a.shape), np.dtype(dtype))


__all__ = [
    "CTypes",
    "CVal",
    "ExportError",
    "Stmt",
    "check_identifier",
    "constant",
    "elements",
    "prune",
    "render",
]
