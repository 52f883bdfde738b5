"""The C translation of each elementwise and structural primitive (``RULES``).

A rule takes the emitter, the block of statements it appends to, the equation and its inputs
(``CVal``) and returns the outputs. Elementwise rules write one ``const`` local per element;
structural rules only rearrange elements. Integer and boolean elements that are all constants
are folded, so that static indices stay static. Where C and XLA differ:

- ``max``/``min``/``clamp`` of floats are ``fmax``/``fmin``: equal to XLA's on every non-NaN
  input, but a NaN operand gives the other operand instead of NaN;
- integer overflow is undefined in C and wraps in XLA (only indices and counters are integers);
- a float-to-integer conversion out of the integer's range is undefined in C.
"""

from __future__ import annotations

import math

import numpy as np

from piezojax.export._c import CVal, ExportError, constant, elements

#: primitive name -> rule(em, block, eqn, ins) -> list[CVal]
RULES: dict = {}


def rule(*names):
    def register(f):
        for n in names:
            RULES[n] = f
        return f

    return register


def _out(eqn, k=0):
    aval = eqn.outvars[k].aval
    return tuple(aval.shape), np.dtype(aval.dtype)


def _is_float(dtype) -> bool:
    return np.dtype(dtype).kind == "f"


def _python(value, dtype):
    """A folded constant as the Python number of ``dtype``."""
    kind = np.dtype(dtype).kind
    return bool(value) if kind == "b" else int(value) if kind in "iu" else float(value)


def elementwise(em, block, eqn, ins, expr, fold=None):
    """One local per element: ``expr(t, ops, dtypes)`` builds its C expression from the operands'
    atoms; ``fold(*values)`` computes an integer or boolean element whose operands are all
    constants."""
    shape, dtype = _out(eqn)
    arrays = [np.broadcast_to(v.elems, shape) for v in ins]
    dtypes = [v.dtype for v in ins]
    out = np.empty(shape, dtype=object)
    for idx in np.ndindex(*shape):
        es = [a[idx] for a in arrays]
        if fold is not None and dtype.kind in "biu" and not any(isinstance(e, str) for e in es):
            out[idx] = _python(fold(*es), dtype)
            continue
        ops = [em.atom(e, d) for e, d in zip(es, dtypes, strict=True)]
        out[idx] = em.let(block, dtype, expr(em.types, ops, dtypes), es)
    return [CVal(out, dtype)]


def _simple(expr, fold=None):
    return lambda em, block, eqn, ins: elementwise(em, block, eqn, ins, expr, fold)


def _trunc_div(a, b):
    q = abs(a) // abs(b)
    return q if (a >= 0) == (b >= 0) else -q


for _name, _op, _fold in [
    ("add", "+", lambda a, b: a + b),
    ("sub", "-", lambda a, b: a - b),
    ("mul", "*", lambda a, b: a * b),
    ("lt", "<", lambda a, b: a < b),
    ("le", "<=", lambda a, b: a <= b),
    ("gt", ">", lambda a, b: a > b),
    ("ge", ">=", lambda a, b: a >= b),
    ("eq", "==", lambda a, b: a == b),
    ("ne", "!=", lambda a, b: a != b),
    ("and", "&", lambda a, b: a & b),
    ("or", "|", lambda a, b: a | b),
    ("xor", "^", lambda a, b: a ^ b),
]:
    RULES[_name] = _simple(lambda t, o, d, op=_op: f"{o[0]} {op} {o[1]}", _fold)

# XLA's integer division truncates towards zero and its remainder takes the dividend's sign,
# as C99's / and % do; for floats the remainder is fmod.
RULES["div"] = _simple(lambda t, o, d: f"{o[0]} / {o[1]}", _trunc_div)
RULES["rem"] = _simple(
    lambda t, o, d: f"{t.fn('fmod')}({o[0]}, {o[1]})" if _is_float(d[0]) else f"{o[0]} % {o[1]}",
    lambda a, b: a - b * _trunc_div(a, b),
)
RULES["max"] = _simple(
    lambda t, o, d: (
        f"{t.fn('fmax')}({o[0]}, {o[1]})"
        if _is_float(d[0])
        else f"{o[0]} > {o[1]} ? {o[0]} : {o[1]}"
    ),
    max,
)
RULES["min"] = _simple(
    lambda t, o, d: (
        f"{t.fn('fmin')}({o[0]}, {o[1]})"
        if _is_float(d[0])
        else f"{o[0]} < {o[1]} ? {o[0]} : {o[1]}"
    ),
    min,
)
RULES["neg"] = _simple(lambda t, o, d: f"-{o[0]}", lambda a: -a)
RULES["not"] = _simple(
    lambda t, o, d: f"!{o[0]}" if np.dtype(d[0]).kind == "b" else f"~{o[0]}",
    lambda a: (not a) if isinstance(a, bool) else ~a,
)
RULES["abs"] = _simple(
    lambda t, o, d: (
        f"{t.fn('fabs')}({o[0]})" if _is_float(d[0]) else f"{o[0]} < 0 ? -{o[0]} : {o[0]}"
    ),
    abs,
)


def _sign(t, o, d):
    # jnp.sign: -1, 0 or 1, and the argument itself for ±0 and NaN (as XLA's sign).
    if not _is_float(d[0]):
        return f"({o[0]} > 0) - ({o[0]} < 0)"
    one, zero = t.literal(1.0, d[0]), t.literal(0.0, d[0])
    return f"{o[0]} > {zero} ? {one} : ({o[0]} < {zero} ? {t.literal(-1.0, d[0])} : {o[0]})"


RULES["sign"] = _simple(_sign, lambda a: (a > 0) - (a < 0))

#: Unary primitives that are a <math.h> function of the same name.
MATH_FUNCTIONS = (
    "exp exp2 log log1p expm1 tanh sin cos tan asin acos atan sinh cosh asinh acosh atanh sqrt "
    "cbrt erf erfc lgamma floor ceil"
).split()
for _name in MATH_FUNCTIONS:
    RULES[_name] = _simple(lambda t, o, d, f=_name: f"{t.fn(f)}({o[0]})")
for _name in ("atan2", "nextafter"):
    RULES[_name] = _simple(lambda t, o, d, f=_name: f"{t.fn(f)}({o[0]}, {o[1]})")

RULES["rsqrt"] = _simple(lambda t, o, d: f"{t.literal(1.0, d[0])} / {t.fn('sqrt')}({o[0]})")
RULES["logistic"] = _simple(
    lambda t, o, d: f"{t.literal(1.0, d[0])} / ({t.literal(1.0, d[0])} + {t.fn('exp')}(-{o[0]}))"
)
RULES["square"] = _simple(lambda t, o, d: f"{o[0]} * {o[0]}", lambda a: a * a)
RULES["is_finite"] = _simple(lambda t, o, d: f"isfinite({o[0]}) != 0")


def _pow(t, o, d):
    y = o[1] if _is_float(d[1]) else f"({t.ctype(d[0])}){o[1]}"
    return f"{t.fn('pow')}({o[0]}, {y})"


RULES["pow"] = _simple(_pow)


@rule("round")
def _round(em, block, eqn, ins):
    # rounding_method 0: half away from zero (C's round); 1: half to even (rint, in C's default
    # rounding mode)
    f = "round" if int(eqn.params["rounding_method"]) == 0 else "rint"
    return elementwise(em, block, eqn, ins, lambda t, o, d: f"{t.fn(f)}({o[0]})")


@rule("integer_pow")
def _integer_pow(em, block, eqn, ins):
    """Square and multiply in the order of JAX's lowering, so the products round alike."""
    y = int(eqn.params["y"])
    (x,) = ins
    shape, dtype = _out(eqn)
    out = []
    for e in x.elems.reshape(-1):
        if not isinstance(e, str) and dtype.kind in "iu":
            out.append(int(e) ** y)
            continue
        if y == 0:
            out.append(_python(1, dtype))
            continue
        acc, base, n = None, e, abs(y)
        while n:
            if n & 1:
                acc = base if acc is None else em.binary(block, dtype, "*", acc, base)
            n >>= 1
            if n:
                base = em.binary(block, dtype, "*", base, base)
        if y < 0:
            acc = em.binary(block, dtype, "/", _python(1, dtype), acc)
        out.append(acc)
    return [CVal(elements(out, shape), dtype)]


@rule("convert_element_type")
def _convert(em, block, eqn, ins):
    (x,) = ins
    shape, dtype = _out(eqn)
    t = em.types
    same = t.ctype(x.dtype) == t.ctype(dtype) and (dtype.kind != "b" or x.dtype.kind == "b")
    out = []
    for e in x.elems.reshape(-1):
        if not isinstance(e, str):
            v = math.trunc(e) if dtype.kind in "iu" and isinstance(e, float) else e
            out.append(_python(v, dtype))
        elif same:
            out.append(e)
        elif dtype.kind == "b":
            out.append(em.let(block, dtype, f"{e} != {t.literal(0, x.dtype)}", [e]))
        else:
            out.append(em.let(block, dtype, f"({t.ctype(dtype)}){e}", [e]))
    return [CVal(elements(out, shape), dtype)]


@rule("copy", "copy_p", "stop_gradient")
def _identity(em, block, eqn, ins):
    return list(ins)


@rule("select_n")
def _select_n(em, block, eqn, ins):
    """``select_n(p, c0, c1, ...)`` is ``c[p]``: ``p ? c1 : c0`` for a boolean predicate."""
    pred, cases = ins[0], ins[1:]
    shape, dtype = _out(eqn)
    p = np.broadcast_to(pred.elems, shape)
    cs = [np.broadcast_to(c.elems, shape) for c in cases]
    out = np.empty(shape, dtype=object)
    for idx in np.ndindex(*shape):
        out[idx] = em.select(block, dtype, p[idx], pred.dtype, [c[idx] for c in cs])
    return [CVal(out, dtype)]


@rule("clamp")
def _clamp(em, block, eqn, ins):
    """``clamp(lo, x, hi)`` = min(max(x, lo), hi), as JAX defines it."""

    def expr(t, o, d):
        lo, x, hi = o
        if _is_float(d[1]):
            return f"{t.fn('fmin')}({t.fn('fmax')}({x}, {lo}), {hi})"
        return f"{x} < {lo} ? {lo} : ({x} > {hi} ? {hi} : {x})"

    return elementwise(em, block, eqn, ins, expr, lambda lo, x, hi: min(max(x, lo), hi))


# --- structural: elements rearranged, no code --------------------------------------------


@rule("reshape", "squeeze", "expand_dims")
def _reshape(em, block, eqn, ins):
    x = ins[0]
    shape, dtype = _out(eqn)
    elems = x.elems
    if eqn.primitive.name == "reshape" and eqn.params.get("dimensions") is not None:
        elems = np.transpose(elems, eqn.params["dimensions"])  # squeeze's are the dropped axes
    return [CVal(elems.reshape(shape), dtype)]


@rule("broadcast_in_dim")
def _broadcast_in_dim(em, block, eqn, ins):
    x = ins[0]
    shape, dtype = _out(eqn)
    expanded = [1] * len(shape)
    for i, d in enumerate(eqn.params["broadcast_dimensions"]):
        expanded[d] = x.shape[i]
    return [CVal(np.broadcast_to(x.elems.reshape(expanded), shape), dtype)]


@rule("slice")
def _slice(em, block, eqn, ins):
    p = eqn.params
    strides = p["strides"] or (1,) * len(p["start_indices"])
    index = tuple(
        slice(s, l, st)
        for s, l, st in zip(p["start_indices"], p["limit_indices"], strides, strict=True)
    )
    return [CVal(ins[0].elems[index], ins[0].dtype)]


def _static_starts(eqn, indices, operand_shape, sizes):
    starts = []
    for v, dim, size in zip(indices, operand_shape, sizes, strict=True):
        (e,) = v.elems.reshape(-1)
        if isinstance(e, str):
            raise ExportError(
                f"primitive {eqn.primitive.name!r} with a run-time index is not supported by the "
                "C emitter: index small arrays with static Python integers"
            )
        starts.append(min(max(int(e), 0), dim - size))  # XLA clamps the start into range
    return starts


@rule("dynamic_slice")
def _dynamic_slice(em, block, eqn, ins):
    x, indices = ins[0], ins[1:]
    sizes = eqn.params["slice_sizes"]
    starts = _static_starts(eqn, indices, x.shape, sizes)
    index = tuple(slice(s, s + n) for s, n in zip(starts, sizes, strict=True))
    return [CVal(x.elems[index], x.dtype)]


@rule("dynamic_update_slice")
def _dynamic_update_slice(em, block, eqn, ins):
    x, update, indices = ins[0], ins[1], ins[2:]
    starts = _static_starts(eqn, indices, x.shape, update.shape)
    elems = np.array(x.elems, dtype=object)
    elems[tuple(slice(s, s + n) for s, n in zip(starts, update.shape, strict=True))] = update.elems
    return [CVal(elems, x.dtype)]


@rule("concatenate")
def _concatenate(em, block, eqn, ins):
    shape, dtype = _out(eqn)
    return [CVal(np.concatenate([v.elems for v in ins], axis=eqn.params["dimension"]), dtype)]


@rule("stack")
def _stack(em, block, eqn, ins):
    shape, dtype = _out(eqn)
    return [CVal(np.stack([v.elems for v in ins], axis=eqn.params["axis"]), dtype)]


@rule("split")
def _split(em, block, eqn, ins):
    cuts = np.cumsum([int(s) for s in eqn.params["sizes"]])[:-1]
    parts = np.split(ins[0].elems, cuts, axis=eqn.params["axis"])
    return [CVal(p, ins[0].dtype) for p in parts]


@rule("transpose")
def _transpose(em, block, eqn, ins):
    return [CVal(np.transpose(ins[0].elems, eqn.params["permutation"]), ins[0].dtype)]


@rule("rev")
def _rev(em, block, eqn, ins):
    return [CVal(np.flip(ins[0].elems, axis=tuple(eqn.params["dimensions"])), ins[0].dtype)]


@rule("iota")
def _iota(em, block, eqn, ins):
    shape, dtype = _out(eqn)
    d = eqn.params["dimension"]
    values = np.broadcast_to(
        np.arange(shape[d]).reshape([-1 if i == d else 1 for i in range(len(shape))]), shape
    )
    return [constant(values.astype(dtype), dtype)]


# --- reductions and contractions: one local per output element ---------------------------

_REDUCERS = {
    "reduce_sum": ("+", 0),
    "reduce_prod": ("*", 1),
    "reduce_max": ("max", -math.inf),
    "reduce_min": ("min", math.inf),
    "reduce_and": ("&", True),
    "reduce_or": ("|", False),
}


@rule(*_REDUCERS)
def _reduce(em, block, eqn, ins):
    """Left to right over the reduced axes (XLA's order may differ: a few roundings)."""
    (x,) = ins
    op, identity = _REDUCERS[eqn.primitive.name]
    shape, dtype = _out(eqn)
    axes = tuple(eqn.params["axes"])
    kept = [i for i in range(x.elems.ndim) if i not in axes]
    grouped = np.transpose(x.elems, kept + list(axes)).reshape(shape + (-1,))
    out = np.empty(shape, dtype=object)
    for idx in np.ndindex(*shape):
        terms = list(grouped[idx])
        if not terms:
            if op in ("max", "min") and not _is_float(dtype):
                raise ExportError(f"{eqn.primitive.name} of an empty integer array")
            out[idx] = _python(identity, dtype)
            continue
        acc = terms[0]
        for term in terms[1:]:
            acc = em.binary(block, dtype, op, acc, term)
        out[idx] = acc
    return [CVal(out, dtype)]


@rule("dot_general")
def _dot_general(em, block, eqn, ins):
    """Each output element as one sum of products, in the order of the contracted index."""
    lhs, rhs = ins
    (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
    shape, dtype = _out(eqn)
    lf = [i for i in range(lhs.elems.ndim) if i not in lc and i not in lb]
    rf = [i for i in range(rhs.elems.ndim) if i not in rc and i not in rb]
    L = np.transpose(lhs.elems, list(lb) + lf + list(lc))
    R = np.transpose(rhs.elems, list(rb) + rf + list(rc))
    nb, nl = len(lb), len(lf)
    csize = int(np.prod([lhs.shape[i] for i in lc], dtype=int))
    L = L.reshape(L.shape[: nb + nl] + (csize,))
    R = R.reshape(R.shape[: nb + len(rf)] + (csize,))
    out = np.empty(shape, dtype=object)
    for idx in np.ndindex(*shape):
        b, i, j = idx[:nb], idx[nb : nb + nl], idx[nb + nl :]
        pairs = list(zip(L[b + i], R[b + j], strict=True))
        if not pairs:
            out[idx] = _python(0, dtype)
            continue
        products = [(em.atom(a, lhs.dtype), em.atom(c, rhs.dtype)) for a, c in pairs]
        expr = " + ".join(f"{a} * {c}" for a, c in products)
        out[idx] = em.let(block, dtype, expr, [e for p in pairs for e in p])
    return [CVal(out, dtype)]


__all__ = ["MATH_FUNCTIONS", "RULES", "elementwise", "rule"]
