"""Floating-point operations per call, counted from a jaxpr (the figure "flops per step").

A flop is one floating-point arithmetic operation or elementary-function evaluation on one
element: ``add``, ``sub``, ``mul``, ``div``, ``rem``, ``square``, ``sqrt``, ``rsqrt``, ``exp``,
``log``, ``tanh``, ``pow``, ``logistic`` and the other <math.h> functions count one each;
``integer_pow`` counts its multiplications (square and multiply, as emitted) and one division
for a negative power; a reduction over n elements counts n - 1; a dot product of length n counts
2n - 1. Not counted: comparisons, selects, ``max``/``min``/``clamp``, ``abs``/``neg``/``sign``
(sign-bit and comparison work), conversions, structural operations and integer arithmetic. A
``scan`` body counts ``length`` times, calls are counted inline, and a ``cond`` counts every
branch (the C evaluates them all); a ``while`` loop has no static trip count and is refused.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from piezojax.export._c import ExportError

#: Primitives that cost one flop per output element.
ONE_FLOP = frozenset(
    "add sub mul div rem square sqrt rsqrt cbrt exp exp2 log log1p expm1 tanh logistic sin cos "
    "tan asin acos atan sinh cosh asinh acosh atanh atan2 erf erfc lgamma pow".split()
)
_CALLS = frozenset(
    "pjit jit closed_call core_call custom_jvp_call custom_vjp_call custom_vjp_call_jaxpr remat "
    "remat2 checkpoint".split()
)


def _size(aval) -> int:
    return int(np.prod(aval.shape, dtype=int))


def _is_float(aval) -> bool:
    return np.dtype(aval.dtype).kind == "f"


def _integer_pow_cost(y: int) -> int:
    n, cost, acc = abs(y), 0, False
    while n:
        if n & 1:
            cost += acc
            acc = True
        n >>= 1
        cost += bool(n)
    return cost + (y < 0)


def _count(jaxpr, times: int, out: Counter) -> None:
    for eqn in jaxpr.eqns:
        name, p = eqn.primitive.name, eqn.params
        if name in _CALLS:
            sub = p.get("jaxpr", p.get("call_jaxpr"))
            _count(getattr(sub, "jaxpr", sub), times, out)
        elif name == "scan":
            _count(p["jaxpr"].jaxpr, times * int(p["length"]), out)
        elif name == "cond":
            for b in p["branches"]:
                _count(b.jaxpr, times, out)
        elif name == "while":
            raise ExportError("a while loop has no static trip count: its flops are not defined")
        elif not eqn.outvars or not _is_float(eqn.outvars[0].aval):
            continue
        elif name in ONE_FLOP:
            out[name] += times * _size(eqn.outvars[0].aval)
        elif name == "integer_pow":
            out[name] += times * _size(eqn.outvars[0].aval) * _integer_pow_cost(int(p["y"]))
        elif name in ("reduce_sum", "reduce_prod"):
            (x,) = eqn.invars
            n_out = _size(eqn.outvars[0].aval)
            out[name] += times * (_size(x.aval) - n_out)
        elif name == "dot_general":
            (lc, _), _ = p["dimension_numbers"]
            n = int(np.prod([eqn.invars[0].aval.shape[i] for i in lc], dtype=int))
            out[name] += times * _size(eqn.outvars[0].aval) * max(2 * n - 1, 0)


def flop_counts(closed) -> dict[str, int]:
    """Flops per call of the closed jaxpr ``closed``, by primitive (module docstring)."""
    out: Counter = Counter()
    _count(closed.jaxpr, 1, out)
    return dict(sorted(out.items()))


def count_flops(closed) -> int:
    """Flops per call of the closed jaxpr ``closed`` (what counts: the module docstring)."""
    return sum(flop_counts(closed).values())


__all__ = ["ONE_FLOP", "count_flops", "flop_counts"]
