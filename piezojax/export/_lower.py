"""The emitter proper: a walk over a jaxpr that appends C statements, with the rules for calls
(inlined), ``scan`` and ``while`` (C loops with the carry in locals) and ``cond`` (every branch
evaluated, then selected: the jaxpr is pure, so only the cost differs)."""

from __future__ import annotations

import re
from collections import Counter

import numpy as np

from piezojax.export._c import CTypes, CVal, ExportError, Stmt, constant, elements, prune
from piezojax.export._rules import RULES, rule

#: Names that the emitter gives its locals (``t12``) and loop counters (``i3``).
RESERVED = re.compile(r"^[ti]\d+$")


def supported_primitives() -> tuple[str, ...]:
    """The primitives the C emitter translates, sorted."""
    return tuple(sorted(RULES))


class Emitter:
    """State of one emission: C types, a counter for fresh names, and which local array each
    array-element atom reads (``bases``), and the primitives met (``seen``)."""

    def __init__(self, types: CTypes):
        self.types = types
        self.count = 0
        self.bases: dict[str, str] = {}
        self.seen: Counter = Counter()

    def fresh(self, prefix: str = "t") -> str:
        self.count += 1
        return f"{prefix}{self.count}"

    def atom(self, e, dtype) -> str:
        return e if isinstance(e, str) else self.types.literal(e, dtype)

    def uses(self, es) -> frozenset:
        return frozenset(self.bases.get(e, e) for e in es if isinstance(e, str))

    def let(self, block, dtype, expr: str, operands) -> str:
        """A new ``const`` local holding ``expr`` (which reads ``operands``)."""
        name = self.fresh()
        text = f"const {self.types.ctype(dtype)} {name} = {expr};"
        block.append(Stmt(text, name, self.uses(operands)))
        return name

    def binary(self, block, dtype, op: str, a, b) -> str:
        x, y = self.atom(a, dtype), self.atom(b, dtype)
        if op in ("max", "min"):
            if np.dtype(dtype).kind == "f":
                expr = f"{self.types.fn('f' + op)}({x}, {y})"
            else:
                expr = f"{x} {'>' if op == 'max' else '<'} {y} ? {x} : {y}"
        else:
            expr = f"{x} {op} {y}"
        return self.let(block, dtype, expr, [a, b])

    def select(self, block, dtype, p, pdtype, cases):
        """``cases[p]`` (``p`` a boolean or an index in range), a constant ``p`` picked now."""
        if not isinstance(p, str):
            return cases[min(max(int(p), 0), len(cases) - 1)]
        if len(cases) == 1:
            return cases[0]
        ops = [self.atom(c, dtype) for c in cases]
        if np.dtype(pdtype).kind == "b" and len(cases) == 2:
            expr = f"{p} ? {ops[1]} : {ops[0]}"
        else:
            expr = ops[-1]
            for k in range(len(cases) - 2, -1, -1):
                inner = expr if k == len(cases) - 2 else f"({expr})"
                expr = f"{p} == {k} ? {ops[k]} : {inner}"
        return self.let(block, dtype, expr, [p, *cases])

    def variables(self, block, val: CVal) -> CVal:
        """Mutable locals initialised to ``val`` (a loop carry)."""
        names = []
        for e in val.elems.reshape(-1):
            n = self.fresh()
            text = f"{self.types.ctype(val.dtype)} {n} = {self.atom(e, val.dtype)};"
            block.append(Stmt(text, n, self.uses([e])))
            names.append(n)
        return CVal(elements(names, val.shape), val.dtype)

    def updates(self, block, carry: list[CVal], new: list[CVal]) -> list[Stmt]:
        """The assignments of ``new`` to ``carry``; a new value that is itself a carry is first
        copied (in ``block``) so that the assignments may run in any order."""
        names = {n for c in carry for n in c.elems.reshape(-1)}
        writes = []
        for c, v in zip(carry, new, strict=True):
            for n, e in zip(
                c.elems.reshape(-1), np.broadcast_to(v.elems, c.shape).reshape(-1), strict=True
            ):
                if isinstance(e, str) and e == n:
                    continue
                if isinstance(e, str) and e in names:
                    e = self.let(block, c.dtype, e, [e])
                writes.append(Stmt(f"{n} = {self.atom(e, c.dtype)};", n, self.uses([e])))
        return writes

    def run(self, block, jaxpr, consts, args: list[CVal]) -> list[CVal]:
        """Append the statements of ``jaxpr`` (an open jaxpr, its ``consts`` bound to its
        constvars) applied to ``args``; return its outputs."""
        if len(args) != len(jaxpr.invars):
            raise ExportError(f"a jaxpr of {len(jaxpr.invars)} inputs got {len(args)}")
        env = {}
        for v, c in zip(jaxpr.constvars, consts, strict=True):
            env[v] = constant(np.asarray(c), v.aval.dtype)
        for v, a in zip(jaxpr.invars, args, strict=True):
            env[v] = a
        for eqn in jaxpr.eqns:
            name = eqn.primitive.name
            f = RULES.get(name)
            if f is None:
                raise ExportError(
                    f"primitive {name!r} is not supported by the C emitter (supported: "
                    f"{', '.join(supported_primitives())})"
                )
            self.seen[name] += 1
            outs = f(self, block, eqn, [self.read(env, a) for a in eqn.invars])
            for v, o in zip(eqn.outvars, outs, strict=True):
                env[v] = o
        return [self.read(env, v) for v in jaxpr.outvars]

    @staticmethod
    def read(env, atom) -> CVal:
        if hasattr(atom, "val"):  # a literal of the jaxpr
            return constant(atom.val, atom.aval.dtype)
        return env[atom]


def _sub_jaxpr(params):
    sub = params.get("jaxpr", params.get("call_jaxpr"))
    return (sub.jaxpr, sub.consts) if hasattr(sub, "consts") else (sub, ())


@rule(
    "pjit", "jit", "closed_call", "core_call", "custom_jvp_call", "custom_vjp_call",
    "custom_vjp_call_jaxpr", "remat", "remat2", "checkpoint",
)  # fmt: skip
def _inline(em, block, eqn, ins):
    """A call: its jaxpr inlined (a custom derivative's primal, the derivative dropped)."""
    jaxpr, consts = _sub_jaxpr(eqn.params)
    return em.run(block, jaxpr, consts, ins)


@rule("piezojax_fusion_barrier")
def _fusion_barrier(em, block, eqn, ins):
    return list(ins[:-1])  # the values, unchanged; the last operand is the predicate


@rule("optimization_barrier")
def _optimization_barrier(em, block, eqn, ins):
    return list(ins)


@rule("scan")
def _scan(em, block, eqn, ins):
    """A ``for`` loop over ``length``: the carry in locals, each ``xs`` in a local array read
    at the loop index, each ``ys`` in a local array written there."""
    p = eqn.params
    body, length, reverse = p["jaxpr"], int(p["length"]), bool(p["reverse"])
    nc, nk = p["num_consts"], p["num_carry"]
    consts, init, xs = ins[:nc], ins[nc : nc + nk], ins[nc + nk :]
    t = em.types
    carry = [em.variables(block, v) for v in init]
    i = em.fresh("i")
    row = f"{length - 1} - {i}" if reverse else i

    def at(name, m, j):
        r = f"({row})" if reverse else row
        atom = f"{name}[{row if m == 1 else f'{r} * {m} + {j}'}]"
        em.bases[atom] = name
        return atom

    x_vals = []
    for v in xs:
        m = int(np.prod(v.shape[1:], dtype=int))
        if v.elems.size == 0:
            x_vals.append(CVal(np.empty(v.shape[1:], dtype=object), v.dtype))
            continue
        name = em.fresh()
        flat = v.elems.reshape(-1)
        init_list = ", ".join(em.atom(e, v.dtype) for e in flat)
        text = f"const {t.ctype(v.dtype)} {name}[{flat.size}] = {{{init_list}}};"
        block.append(Stmt(text, name, em.uses(flat)))
        x_vals.append(CVal(elements([at(name, m, j) for j in range(m)], v.shape[1:]), v.dtype))
    loop = Stmt(f"for (int {i} = 0; {i} < {length}; ++{i})", body=[])
    outs = em.run(loop.body, body.jaxpr, body.consts, [*consts, *carry, *x_vals])
    writes = em.updates(loop.body, carry, outs[:nk])
    ys = []
    for k, y in enumerate(outs[nk:]):
        shape, dtype = (
            tuple(eqn.outvars[nk + k].aval.shape),
            np.dtype(eqn.outvars[nk + k].aval.dtype),
        )
        m = int(np.prod(shape[1:], dtype=int))
        if length * m == 0:
            ys.append(CVal(np.empty(shape, dtype=object), dtype))
            continue
        name = em.fresh()
        block.append(Stmt(f"{t.ctype(dtype)} {name}[{length * m}];", name))
        for j, e in enumerate(np.broadcast_to(y.elems, shape[1:]).reshape(-1)):
            text = f"{at(name, m, j)} = {em.atom(e, dtype)};"
            loop.body.append(Stmt(text, name, em.uses([e])))
        flat = [f"{name}[{k}]" for k in range(length * m)]
        em.bases.update({a: name for a in flat})
        ys.append(CVal(elements(flat, shape), dtype))
    loop.body.extend(writes)  # after the ys, which may read the carry's old values
    block.append(loop)
    return [*carry, *ys]


@rule("while")
def _while(em, block, eqn, ins):
    """``for (;;)``: the condition's statements, ``if (!c) break;``, the body's, the carry
    updated."""
    p = eqn.params
    cond, body = p["cond_jaxpr"], p["body_jaxpr"]
    cn, bn = p["cond_nconsts"], p["body_nconsts"]
    cconsts, bconsts, init = ins[:cn], ins[cn : cn + bn], ins[cn + bn :]
    carry = [em.variables(block, v) for v in init]
    loop = Stmt("for (;;)", body=[])
    (pred,) = em.run(loop.body, cond.jaxpr, cond.consts, [*cconsts, *carry])
    (c,) = pred.elems.reshape(-1)
    test = f"if (!{em.atom(c, pred.dtype)}) break;"
    loop.body.append(Stmt(test, uses=em.uses([c]), root=True))
    outs = em.run(loop.body, body.jaxpr, body.consts, [*bconsts, *carry])
    loop.body.extend(em.updates(loop.body, carry, outs))
    block.append(loop)
    return carry


@rule("cond")
def _cond(em, block, eqn, ins):
    index, ops = ins[0], ins[1:]
    results = [em.run(block, b.jaxpr, b.consts, ops) for b in eqn.params["branches"]]
    (ix,) = index.elems.reshape(-1)
    outs = []
    for k, v in enumerate(eqn.outvars):
        shape, dtype = tuple(v.aval.shape), np.dtype(v.aval.dtype)
        cases = [np.broadcast_to(r[k].elems, shape) for r in results]
        out = np.empty(shape, dtype=object)
        for idx in np.ndindex(*shape):
            out[idx] = em.select(block, dtype, ix, index.dtype, [c[idx] for c in cases])
        outs.append(CVal(out, dtype))
    return outs


def _leading_name(expr: str) -> str:
    m = re.match(r"[(*\s]*([A-Za-z_]\w*)", expr)
    return m.group(1) if m else ""


def lower(closed, inputs, outputs, types: CTypes):
    """The statements of the closed jaxpr ``closed``: ``inputs`` are the C expressions of its
    inputs, ``outputs`` the lvalues its outputs are written to (an array's base ``b``: elements
    ``b[k]``, row-major), ``None`` for one scalar to ``return`` after the writes. Returns the
    kept statements, the names they read, and the primitives met."""
    jaxpr = closed.jaxpr
    if len(inputs) != len(jaxpr.invars) or len(outputs) != len(jaxpr.outvars):
        raise ValueError(
            f"the jaxpr has {len(jaxpr.invars)} inputs and {len(jaxpr.outvars)} outputs; got "
            f"{len(inputs)} input and {len(outputs)} output expressions"
        )
    for expr in [*inputs, *(o for o in outputs if o is not None)]:
        if RESERVED.match(_leading_name(expr)):
            raise ValueError(f"{expr!r}: names t<digits> and i<digits> are the emitter's")
    if sum(o is None for o in outputs) > 1:
        raise ValueError("at most one output can be returned (outputs entry None)")
    em = Emitter(types)
    args, input_atoms = [], set()
    for v, expr in zip(jaxpr.invars, inputs, strict=True):
        shape = tuple(v.aval.shape)
        n = int(np.prod(shape, dtype=int))
        es = [expr] if shape == () else [f"{expr}[{k}]" for k in range(n)]
        types.ctype(v.aval.dtype)  # refuses an unsupported dtype here, naming it
        input_atoms.update(es)
        args.append(CVal(elements(es, shape), np.dtype(v.aval.dtype)))
    block: list[Stmt] = []
    results = em.run(block, jaxpr, closed.consts, args)
    writes = []
    for val, target in zip(results, outputs, strict=True):
        flat = [em.let(block, val.dtype, e, [e]) if isinstance(e, str) and e in input_atoms
                else e for e in val.elems.reshape(-1)]  # fmt: skip
        if target is None:
            if len(flat) != 1:
                raise ValueError(f"a returned output must be a scalar, got shape {val.shape}")
            text = f"return {em.atom(flat[0], val.dtype)};"
            writes.append(Stmt(text, uses=em.uses(flat), root=True))
            continue
        lvals = [target] if val.shape == () else [f"{target}[{k}]" for k in range(len(flat))]
        for lv, e in zip(lvals, flat, strict=True):
            writes.append(Stmt(f"{lv} = {em.atom(e, val.dtype)};", uses=em.uses([e]), root=True))
    writes.sort(key=lambda s: s.text.startswith("return "))
    block.extend(writes)
    stmts, read = prune(block)
    return stmts, read, dict(em.seen)


__all__ = ["Emitter", "lower", "supported_primitives"]
