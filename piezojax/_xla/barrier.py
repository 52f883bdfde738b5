r"""The fusion barrier: a value passed unchanged through a conditional that XLA cannot fuse across.

XLA:CPU fuses a whole Dormand-Prince step into elementwise loops that recompute every shared
subexpression once per consumer: the control law (two tanh, two divides) once per state
component, and each stage once per later stage. Passing a value through a conditional on an
always-true, run-time predicate (the loop's step counter, not batched under ``vmap``) makes it
materialize once; the values are untouched. Performance only: every placement is an identity
in value and in every derivative (tested).

``materialize(pred, x, primal, tangent)`` puts the barrier in the forward program
(``primal``), in the linearised and so the transposed, reverse-mode program (``tangent``), or
with ``primal = "differentiated"`` in the forward program only where that is differentiated
(the primal half of a JVP, which is also what a rematerialised step recomputes in the reverse
pass), so that a plain simulation does not see it. ``FusionBarriers`` places them in the closed
loop through its hooks (``piezojax.sim.hooks``), by mode and by whether the step is
rematerialised.

Several values of one shape pass a barrier as one stacked array (XLA:CPU has no multi-output
fusion, so each separate value would be its own loop), under ``vmap`` a (k, batch) array so that
each value stays contiguous. The barrier is a primitive (``_barrier_p``) with its own batching,
JVP and transpose rules, so the stacking holds in whichever order ``vmap`` and reverse mode reach
it (a ``jnp.stack`` inside the batched function gives (batch, k), which was slower; a custom
``vmap`` rule is not transposed). Why each placement was kept, and what was tried instead:
docs/performance.md ("Why the step is written as it is"), with the measurements in
benchmarks/RESULTS.md.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax import Array
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir


def materialize(pred: Array, x, primal: bool | str = True, tangent: bool = True):
    """``x`` (a pytree) unchanged, behind the barrier where the module docstring says: in the
    forward program if ``primal`` (``"differentiated"``: only where it is differentiated), in the
    tangent and cotangent programs if ``tangent``. ``pred`` must be true at run time."""
    if primal == "differentiated":
        if not tangent:
            raise ValueError("primal='differentiated' bars the tangent too")
        return _identity_barred_tangent(x, pred, True)
    if primal and tangent:
        return _fusion_barrier(x, pred)
    if primal:
        return _identity_plain_tangent(x, pred)
    if tangent:
        return _identity_barred_tangent(x, pred, False)
    return x


@dataclasses.dataclass(frozen=True)
class FusionBarriers:
    """The closed loop's hooks (``piezojax.sim.hooks.Hooks``) as fusion barriers, for the loop
    ``mode`` and a step that reverse mode rematerialises (``remat``) or not.

    Paper mode: the control law's output v in both programs; each stage's derivative in the
    forward program, and in the tangent only without ``remat`` (forward mode wants it barred,
    a rematerialised step does not); each stage's state in the tangent and the differentiated
    forward program, which keeps the reverse pass from recomputing the stage combinations per
    cotangent and lets the recomputed step write the stage values as one loop. Sampled mode:
    each stage's state and derivative in the differentiated programs only (the plain sampled
    simulation has none; docs/performance.md)."""

    mode: str
    remat: bool

    def at(self, n: Array) -> _AtStep:
        """The hooks of the step whose counter is ``n`` (its predicate ``n >= 0``)."""
        return _AtStep(self, n >= 0)


class _AtStep:
    """``FusionBarriers`` bound to one step's (always true) predicate."""

    def __init__(self, placement: FusionBarriers, pred: Array):
        self.paper = placement.mode == "paper"
        self.remat = placement.remat
        self.pred = pred

    def stage_state(self, x):
        return materialize(self.pred, x, primal="differentiated")

    def stage_rate(self, k):
        if self.paper:
            return materialize(self.pred, k, tangent=not self.remat)
        return materialize(self.pred, k, primal="differentiated")

    def control(self, v):
        return materialize(self.pred, v) if self.paper else v


def _cond_identity(x, pred):
    return jax.lax.cond(pred, lambda a: a, lambda a: jax.tree.map(jnp.zeros_like, a), x)


def stacked_barrier(xs, pred) -> list:
    """``xs`` through one conditional: stacked along a new leading axis where there are several
    of one shape and dtype (one loop writes them all), else as a tuple."""
    xs = tuple(xs)
    if len(xs) > 1 and len({(jnp.shape(a), jnp.result_type(a)) for a in xs}) == 1:
        return list(_cond_identity(jnp.stack(xs), pred))
    return list(_cond_identity(xs, pred))


# The barrier as a primitive, so that it batches (stacking the batched values as a (k, batch)
# array: each value contiguous) and transposes (the barrier on the cotangents) by its own rules,
# in whichever order vmap and reverse mode reach it.
_barrier_p = Primitive("piezojax_fusion_barrier")
_barrier_p.multiple_results = True
_barrier_p.def_impl(lambda *args: stacked_barrier(args[:-1], args[-1]))
_barrier_p.def_abstract_eval(lambda *avals: list(avals[:-1]))
mlir.register_lowering(
    _barrier_p,
    mlir.lower_fun(lambda *args: stacked_barrier(args[:-1], args[-1]), multiple_results=True),
)


def _barrier_jvp(primals, tangents):
    tangents = [ad.instantiate_zeros(t) for t in tangents[:-1]]
    return _barrier_p.bind(*primals), _barrier_p.bind(*tangents, primals[-1])


def _barrier_transpose(cts, *args):
    """The barrier on the cotangents of the linear inputs (the others get none)."""
    *xs, pred = args
    linear = [ad.is_undefined_primal(x) for x in xs]
    cts = [ad.instantiate_zeros(c) for c, lin in zip(cts, linear, strict=True) if lin]
    out = iter(_barrier_p.bind(*cts, pred) if cts else ())
    return [next(out) if lin else None for lin in linear] + [None]


def _barrier_batch(args, dims):
    *xs, pred = args
    *x_dims, pred_dim = dims
    if pred_dim is not None:  # not the loop's case (its predicate is the unbatched counter)
        size = pred.shape[pred_dim]
        xs = [batching.bdim_at_front(x, d, size) for x, d in zip(xs, x_dims, strict=True)]
        pred = batching.bdim_at_front(pred, pred_dim, size)
        return list(jax.vmap(lambda p, *a: stacked_barrier(a, p))(pred, *xs)), [0] * len(xs)
    # Bound again on the batched values, so that an enclosing vmap reaches this rule too (the
    # values are stacked where the barrier is lowered). Unbatched values stay so (a custom JVP
    # whose primal output is unbatched needs its tangent unbatched too); a batched one gets its
    # batch axis last where that is its longest axis, else first, so that the longest axis is
    # the contiguous one: one vmap gives (batch,) values, stacked (k, batch); the forward
    # sensitivities' tangents (a vmap inside the rule) under a batch vmap give (tangent,
    # batch) instead of (batch, tangent), which is faster (benchmarks/RESULTS.md).
    moved, out_dims = [], []
    for x, d in zip(xs, x_dims, strict=True):
        if d is None:
            moved.append(x)
            out_dims.append(None)
            continue
        x = jnp.moveaxis(x, d, -1)
        at = x.ndim - 1 if x.shape[-1] >= max(x.shape[:-1], default=0) else 0
        moved.append(jnp.moveaxis(x, -1, at))
        out_dims.append(at)
    return _barrier_p.bind(*moved, pred), out_dims


ad.primitive_jvps[_barrier_p] = _barrier_jvp
ad.primitive_transposes[_barrier_p] = _barrier_transpose
batching.primitive_batchers[_barrier_p] = _barrier_batch


def _fusion_barrier(x, pred):
    """The pytree ``x`` unchanged, through ``_barrier_p``."""
    leaves, tree = jax.tree.flatten(x)
    return jax.tree.unflatten(tree, _barrier_p.bind(*leaves, pred))


@jax.custom_jvp
def _identity_plain_tangent(x, pred):
    return _fusion_barrier(x, pred)


@_identity_plain_tangent.defjvp
def _identity_plain_tangent_jvp(primals, tangents):
    (x, pred), (dx, _) = primals, tangents
    return _fusion_barrier(x, pred), dx


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def _identity_barred_tangent(x, pred, bar_primal: bool):
    """``x``; differentiated, the tangent passes the barrier, and the primal too if
    ``bar_primal``."""
    return x


@_identity_barred_tangent.defjvp
def _identity_barred_tangent_jvp(bar_primal, primals, tangents):
    (x, pred), (dx, _) = primals, tangents
    return (_fusion_barrier(x, pred) if bar_primal else x), _fusion_barrier(dx, pred)


__all__ = ["FusionBarriers", "materialize", "stacked_barrier"]
