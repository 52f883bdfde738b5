r"""How far the generated C (libm) and XLA may differ on one function: a first-order bound.

IEEE 754 makes $+, -, \times, /$ and $\sqrt{}$ correctly rounded in both, so the two differ only
where (a) an elementary function differs in its last bits (glibc against XLA's own
approximations: in float64 up to 7 ulp for ``tanh``, 2 for ``exp`` and ``logistic``, 0-1 for
``log`` and ``pow`` on the CPUs this was checked on; in float32 up to 4 ulp) or (b) XLA fuses
$a b + c$ into one fused multiply-add (it does on CPUs that have one), which skips the rounding
of the product: at most half an ulp of $|ab|$. So each operation's result $t_k$ differs by a
relative $|\delta_k| \le U \varepsilon$ with ``ULPS`` $= U = 16$ (twice the largest difference
seen, FMA included) and $\varepsilon$ the machine epsilon, and to first order the output $y$
differs by at most

$$|y_C - y_{XLA}| \le U \varepsilon\, S(x), \qquad S(x) = \sum_k |t_k\, \partial y / \partial t_k|,$$

the condition number of $y$ with respect to its intermediate results. ``sensitivity`` computes
$S$ exactly: it evaluates the jaxpr with every floating result multiplied by $(1 + \delta_k)$
and differentiates at $\delta = 0$ (forward mode). The
bound assumes that no select flips: a comparison of values both sides compute exactly, or a
select that is continuous where it switches (the saturation at $|s| = L$). Subnormal results
(which XLA flushes to zero) are outside it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

#: Ulps by which one operation may differ between libm/C and XLA (module docstring).
ULPS = 16

_CALLS = frozenset(
    "pjit jit closed_call core_call custom_jvp_call custom_vjp_call custom_vjp_call_jaxpr remat "
    "remat2 checkpoint".split()
)


class _Perturb:
    """Multiplies each floating result by (1 + its delta), taking deltas in order."""

    def __init__(self, delta):
        self.delta, self.n = delta, 0

    def take(self, n: int):
        k, self.n = self.n, self.n + n
        return None if self.delta is None else self.delta[k : k + n]

    def __call__(self, o):
        if not jnp.issubdtype(o.dtype, jnp.floating):
            return o
        d = self.take(int(np.prod(o.shape, dtype=int)))
        return o if d is None else o * (1 + d.reshape(o.shape).astype(o.dtype))


def _spec(a):
    return jax.ShapeDtypeStruct(jnp.shape(a), jnp.result_type(a))


def _scan(eqn, ins, pert):
    p = eqn.params
    body, length, nc, nk = p["jaxpr"], int(p["length"]), p["num_consts"], p["num_carry"]
    consts, carry, xs = ins[:nc], ins[nc : nc + nk], ins[nc + nk :]
    counter = _Perturb(None)
    specs = [*map(_spec, consts), *map(_spec, carry)]
    specs += [jax.ShapeDtypeStruct(jnp.shape(x)[1:], jnp.result_type(x)) for x in xs]
    jax.eval_shape(lambda *a: _interpret(body.jaxpr, body.consts, a, counter), *specs)
    d = pert.take(length * counter.n)
    d = jnp.zeros((length, counter.n)) if d is None else d.reshape(length, counter.n)

    def step(c, inp):
        x_t, d_t = inp
        out = _interpret(body.jaxpr, body.consts, [*consts, *c, *x_t], _Perturb(d_t))
        return out[:nk], out[nk:]

    carry, ys = jax.lax.scan(step, list(carry), (list(xs), d), length=length,
                             reverse=bool(p["reverse"]))  # fmt: skip
    return [*carry, *ys]


def _interpret(jaxpr, consts, args, pert):
    env = dict(zip(jaxpr.constvars, consts, strict=True))
    env.update(zip(jaxpr.invars, args, strict=True))

    def read(a):
        return a.val if hasattr(a, "val") else env[a]

    for eqn in jaxpr.eqns:
        ins, p, name = [read(a) for a in eqn.invars], eqn.params, eqn.primitive.name
        if name in _CALLS:
            sub = p.get("jaxpr", p.get("call_jaxpr"))
            outs = _interpret(getattr(sub, "jaxpr", sub), getattr(sub, "consts", ()), ins, pert)
        elif name == "scan":
            outs = _scan(eqn, ins, pert)
        else:  # a while or cond is bound whole: its outputs perturbed, not its insides
            outs = eqn.primitive.bind(*ins, **p)
            outs = [pert(o) for o in (outs if eqn.primitive.multiple_results else [outs])]
        env.update(zip(eqn.outvars, outs, strict=True))
    return [read(v) for v in jaxpr.outvars]


def sensitivity(fn, example):
    r"""$S(x)$ of the module docstring for every output element of ``fn``: returns a jitted
    function of a batch of arguments (each leaf of ``example``, the tuple of ``fn``'s arguments,
    with a leading batch axis) to an array (batch, number of output elements, in
    ``jax.tree.leaves`` order)."""
    closed = jax.make_jaxpr(fn)(*example)
    counter = _Perturb(None)
    jax.eval_shape(lambda *a: _interpret(closed.jaxpr, closed.consts, a, counter),
                   *map(_spec, jax.tree.leaves(example)))  # fmt: skip
    n = counter.n

    def run(delta, leaves):
        outs = _interpret(closed.jaxpr, closed.consts, leaves, _Perturb(delta))
        return jnp.concatenate([jnp.ravel(o).astype(delta.dtype) for o in outs])

    def S(args):  # forward mode: it passes while loops, and XLA compiles it faster than reverse
        return jnp.abs(jax.jacfwd(run)(jnp.zeros(n), jax.tree.leaves(args))).sum(axis=-1)

    return jax.jit(jax.vmap(S))


def tolerance(fn, example, eps: float):
    """``ULPS * eps * S``: the bound on |C - XLA| (module docstring), as ``sensitivity``'s
    function of a batch of arguments; ``eps`` the machine epsilon of the precision compared
    (2**-52 for double, 2**-23 for float)."""
    S = sensitivity(fn, example)
    return lambda batch: ULPS * eps * np.asarray(S(batch))


__all__ = ["ULPS", "sensitivity", "tolerance"]
