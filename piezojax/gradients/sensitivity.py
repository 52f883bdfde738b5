r"""Forward sensitivities under reverse mode: ``jax.grad`` w.r.t. a few scalars in one forward pass.

Reverse mode through the closed loop costs several forward passes on XLA:CPU whatever is
differentiated: the backward scan recomputes each step and writes every cotangent as its own
small loop. Forward mode carries one tangent per input scalar alongside the state instead, and
for a few scalars that is cheaper (the batch-1 loop's cost is the number of loops per step, not
their width; benchmarks/RESULTS.md). ``forward_sensitive`` gives a function a custom JVP that,
where at most ``max_scalars`` input scalars are perturbed, computes the Jacobian
$J = \partial y / \partial \theta$ of every output with respect to them in its primal part (one
``vmap`` of ``jax.jvp`` over the basis) and applies it as the linear map $J\,\dot\theta$;
reverse mode then transposes only that product ($\bar\theta = J^\top \bar y$). This is the
forward sensitivity analysis of ODE solvers (CVODES' "forward" against its "adjoint" method).
With more perturbed scalars the rule is the plain JVP, so reverse mode is what it was. The
program of the sensitivity pass is traced once, and read before it runs for which outputs
each perturbed leaf reaches: an output that none reaches gets a zero tangent, so that the
tangents are batched under ``vmap`` only where the values are (``_dependencies``).

How many scalars are worth it depends on the batch: at batch 1 the loop's cost is its number of
small loops and one more tangent costs little, in a large batch each tangent costs about a
forward pass. Beyond ``max_scalars`` the rule therefore also takes forward sensitivities while
(scalars) x (batch) stays within ``width``, the batch being the product of the sizes of the
``vmap``-s that the rule can see enclosing it (``_batch_size``), and the Jacobian within
``max_entries`` numbers. Past ``CHUNK`` members the pass runs in chunks of ``CHUNK``
(``_in_chunks``), whose per-step working set stays in cache. Which limits a simulation uses is
the gradient strategy's choice (``piezojax.gradients.strategy``).

The derivatives are those of the function itself in either case (tested against the reverse
pass to roundoff); the cost moves from the backward pass to the forward one, and the memory of
a gradient becomes the Jacobian of the outputs (outputs × perturbed scalars) instead of the
reverse pass's residuals. Forward mode (``jax.jvp``, ``jax.jacfwd``, Hessians) keeps working.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_batching import custom_vmap
from jax.custom_derivatives import SymbolicZero

from piezojax._xla.internals import inputs_read, jaxpr_as_fun


def _is_zero(t) -> bool:
    return isinstance(t, SymbolicZero)


def _inexact(x) -> bool:
    return jnp.issubdtype(jnp.result_type(x), jnp.inexact)


def _float0_zeros(x):
    return np.zeros(np.shape(x), jax.dtypes.float0)


def _batch_size(leaves) -> int:
    """The product of the sizes of the ``vmap``-s enclosing the rule that batch any of
    ``leaves``, as far as the rule sees them: a ``custom_vmap`` identity applied to the leaves
    records the axis size in its batching rule and applies itself again inside it for the
    next enclosing ``vmap``. A ``vmap`` that batches a program already traced (a ``vmap`` of a
    ``jit``-ed function that calls this one) reaches the rule only after it ran, so it counts
    as 1 there."""
    sizes = []

    @custom_vmap
    def probe(*xs):
        return xs

    @probe.def_vmap
    def _rule(axis_size, in_batched, *xs):
        sizes.append(int(axis_size))
        probe(*xs)
        return xs, tuple(in_batched)

    probe(*(jax.lax.stop_gradient(x) for x in leaves))  # the values are not used
    return int(np.prod(sizes))


def _dependencies(jaxpr, n_leaves: int, n_live: int, n_floats: int) -> list[list[int]]:
    """For each float output of ``columns``' program, the perturbed leaves (their indices in
    ``live``) whose basis block its Jacobian reads: the others' columns are structurally zero.

    Needed beyond saving work: ``custom_jvp`` infers under ``vmap`` which outputs are batched
    from the primal function alone (jax-ml/jax#16374), so a tangent must be batched only where
    its primal is. An output that no batched parameter reaches (the time grid, a shared
    reference) must get an unbatched zero tangent, not J @ (batched tangents) with J = 0."""
    deps = []
    for j in range(n_floats):
        used_in = _inputs_read(jaxpr, n_floats + j)  # outputs: floats, jac, others
        deps.append([k for k in range(n_live) if used_in[n_leaves + k]])
    return deps


def _inputs_read(jaxpr, out: int) -> list[bool]:
    """For each input of ``jaxpr``, whether output ``out`` reads it."""
    n_out = len(jaxpr.outvars)
    return inputs_read(jaxpr, [o == out for o in range(n_out)])


def reached(fun: Callable, args: tuple, live) -> list[bool]:
    """For each output leaf of ``fun(*args)``, whether it reads any input leaf that ``live``
    (one bool per leaf of ``args``) marks: which outputs a perturbation of those reaches."""
    closed = jax.make_jaxpr(fun)(*args)
    live = list(live)
    return [any(r and l for r, l in zip(_inputs_read(closed.jaxpr, j), live, strict=True))
            for j in range(len(closed.jaxpr.outvars))]  # fmt: skip


#: forward sensitivities for a batch of more members than this run in chunks of it (``_in_chunks``)
CHUNK = 256


def _in_chunks(closed, args, chunk: int) -> list:
    """``jaxpr_as_fun(closed)(*args)``, where under a ``vmap`` of more than ``chunk`` members
    the members run as a ``lax.map`` over chunks of at most ``chunk`` (each a ``vmap``).

    The forward sensitivities' per-step working set is (values) x (batch); in a batch of
    thousands it outgrows the cache, and chunks keep it there (benchmarks/RESULTS.md). A ``custom_vmap`` gets to split the batch because the rule
    runs inside the enclosing ``vmap``; only the innermost is chunked. An output that no batched
    input reaches is returned unbatched."""
    fun = jaxpr_as_fun(closed)

    @custom_vmap
    def call(*xs):
        return fun(*xs)

    @call.def_vmap
    def _rule(axis_size, in_batched, *xs):
        in_batched = list(in_batched)
        out_batched = [any(r and b for r, b in zip(_inputs_read(closed.jaxpr, j), in_batched,
                                                       strict=True))
                       for j in range(len(closed.jaxpr.outvars))]  # fmt: skip

        def member(batched):
            vals = iter(batched)
            return fun(*(next(vals) if b else x for x, b in zip(xs, in_batched, strict=True)))

        batched = tuple(x for x, b in zip(xs, in_batched, strict=True) if b)
        if not batched:  # a vmap that batches none of the arguments (jacfwd's, say)
            return fun(*xs), out_batched
        if axis_size > chunk:
            out = jax.lax.map(member, batched, batch_size=chunk)
        else:
            out = jax.vmap(member)(batched)
        return [o if b else o[0] for o, b in zip(out, out_batched, strict=True)], out_batched

    return call(*args)


def _apply(J, y, deps: list[int], bounds, t_parts):
    """J @ θ̇ over the blocks ``deps`` only; an unbatched zero where there are none."""
    if not deps:
        return jnp.zeros_like(y)
    cols = np.concatenate([np.arange(bounds[k], bounds[k + 1]) for k in deps])
    if len(cols) < J.shape[-1]:
        J = J[..., cols]
    t = jnp.concatenate([t_parts[k] for k in deps])
    return jnp.tensordot(J, t, axes=1).astype(y.dtype)


def forward_sensitive(fun: Callable, max_scalars: int, sensitivity_fun: Callable | None = None,
                      *, width: int = 0, max_entries: int = 2**24,
                      jvp_for: Callable | None = None):  # fmt: skip
    """``fun(*args)`` with the custom JVP of the module docstring: forward sensitivities when
    the perturbed input scalars n satisfy n <= ``max_scalars``, or n x batch <= ``width`` with
    a Jacobian of at most ``max_entries`` numbers (all batch members together), else the plain
    JVP. Forward sensitivities for a batch of more than ``CHUNK`` members (read when the rule
    runs; 0: never) run in chunks of ``CHUNK`` (``_in_chunks``).

    ``sensitivity_fun`` (same signature and values as ``fun``) is what the forward sensitivities
    differentiate (the closed loop passes a variant whose fusion barriers suit forward mode),
    ``jvp_for(live)`` what the plain JVP differentiates where the inputs that ``live`` marks
    (one bool per leaf of the arguments) are perturbed (default ``fun``, which gives the
    value): the closed loop gives the value by a ``jit``-ed function, outside which the rule
    sees the ``vmap``-s, and differentiates the function it compiles, arranged for the
    perturbed inputs (``piezojax.gradients.packing.pack_model``).
    """
    sens = fun if sensitivity_fun is None else sensitivity_fun
    plain_for = (lambda live: fun) if jvp_for is None else jvp_for

    @jax.custom_jvp
    def wrapped(*args):
        return fun(*args)

    def rule(primals, tangents):
        p_leaves, p_tree = jax.tree.flatten(primals)
        t_leaves = jax.tree.leaves(tangents, is_leaf=_is_zero)
        live = [i for i, (p, t) in enumerate(zip(p_leaves, t_leaves, strict=True))
                if not _is_zero(t) and _inexact(p)]  # fmt: skip
        n = sum(int(np.size(p_leaves[i])) for i in live)

        def plain_jvp():
            dense = [(jnp.zeros_like(p) if _inexact(p) else _float0_zeros(p)) if _is_zero(t) else t
                     for p, t in zip(p_leaves, t_leaves, strict=True)]  # fmt: skip
            plain = plain_for(tuple(i in live for i in range(len(p_leaves))))
            return jax.jvp(plain, primals, tuple(jax.tree.unflatten(p_tree, dense)))

        batch = 1
        if (n > max_scalars and width > 0) or (0 < n <= max_scalars and CHUNK > 0):
            batch = _batch_size(p_leaves)
        if n == 0 or (n > max_scalars and n * batch > width):
            return plain_jvp()
        shapes = [np.shape(p_leaves[i]) for i in live]
        bounds = np.cumsum([0] + [int(np.prod(s)) for s in shapes])
        dtype = jnp.result_type(*(p_leaves[i] for i in live))
        eye = jnp.eye(n, dtype=dtype)
        # one basis block per perturbed leaf, so that which outputs depend on which leaf can be
        # read off the program (``_dependencies``)
        basis = [eye[:, bounds[k] : bounds[k + 1]].reshape((n, *shapes[k]))
                 .astype(jnp.result_type(p_leaves[i])) for k, i in enumerate(live)]  # fmt: skip
        structure = []

        def columns(leaves, basis):
            def at(*vals):
                full = list(leaves)
                for k, i in enumerate(live):
                    full[i] = vals[k]
                out = sens(*jax.tree.unflatten(p_tree, full))
                o_leaves, o_tree = jax.tree.flatten(out)
                structure[:] = [o_tree, [_inexact(o) for o in o_leaves]]
                floats = [o for o in o_leaves if _inexact(o)]
                return floats, [o for o in o_leaves if not _inexact(o)]

            def column(*ts):
                return jax.jvp(at, tuple(leaves[i] for i in live), ts, has_aux=True)

            return jax.vmap(column, out_axes=(None, -1, None))(*basis)

        # Traced once: the program both gives the dependencies and is what runs.
        closed, shape = jax.make_jaxpr(columns, return_shape=True)(p_leaves, basis)
        if n > max_scalars and n * batch * sum(y.size for y in shape[0]) > max_entries:
            return plain_jvp()  # the Jacobian would outgrow the memory of the reverse pass
        args = jax.tree.leaves((p_leaves, basis))
        if 0 < CHUNK < batch:
            flat = _in_chunks(closed, args, CHUNK)
        else:
            flat = jaxpr_as_fun(closed)(*args)
        floats, jac, others = jax.tree.unflatten(jax.tree.structure(shape), flat)
        deps = _dependencies(closed.jaxpr, len(p_leaves), len(live), len(floats))
        o_tree, is_float = structure
        # the outputs of the sensitivity pass (equal to fun's: its barriers are identities)
        values, rest = iter(floats), iter(others)
        out = [next(values) if f else next(rest) for f in is_float]
        t_parts = [jnp.ravel(t_leaves[i]).astype(dtype) for i in live]
        dots = iter(_apply(J, y, d, bounds, t_parts)
                    for J, y, d in zip(jac, floats, deps, strict=True))  # fmt: skip
        dout = [next(dots) if f else _float0_zeros(o) for f, o in zip(is_float, out, strict=True)]
        return jax.tree.unflatten(o_tree, out), jax.tree.unflatten(o_tree, dout)

    wrapped.defjvp(rule, symbolic_zeros=True)
    return wrapped


__all__ = ["forward_sensitive", "reached"]
