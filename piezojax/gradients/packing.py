"""The reverse pass's scan constants packed into one vector (``pack_model``).

The loop's constants (``prepare(params)``: coefficients, gains) are its scan's, and reverse mode
accumulates the cotangent of each in the backward scan's carry, one loop per leaf and step on
XLA:CPU, plus a reduction over the batch per step for a constant shared by a ``vmap``-ed batch.
One vector of the perturbed ones is one accumulation, batched as a whole where any of them is (its
shared entries are summed once, after the loop). Only the reverse pass takes it: the forward
sensitivities and the plain simulation were slower with it (docs/performance.md; the tables:
benchmarks/RESULTS.md, "What made gradients cheaper", item 6, and "Tried and rejected").
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from piezojax.gradients.sensitivity import reached


def pack_model(prepare: Callable, params, live=None):
    """``prepare(params)`` as (packed, unpack): ``unpack(packed)`` is ``prepare(params)``, its
    float leaves that the perturbed inputs ``live`` reach (one bool per leaf of the arguments
    whose first is ``params``; ``None``: none) packed into one vector (where there are at least
    two of the widest float dtype among them; the others stay apart)."""
    leaves, treedef = jax.tree.flatten(prepare(params))
    idx = []
    if live is not None:
        hit = reached(prepare, (params,), live[: len(jax.tree.leaves(params))])
        idx = [i for i, (x, h) in enumerate(zip(leaves, hit, strict=True))
               if h and jnp.issubdtype(jnp.result_type(x), jnp.inexact)]  # fmt: skip
        if idx:  # one dtype per vector: the widest, the others stay apart
            dtype = jnp.result_type(*(leaves[i] for i in idx))
            idx = [i for i in idx if jnp.result_type(leaves[i]) == dtype]
    if len(idx) < 2:
        return leaves, lambda ls: jax.tree.unflatten(treedef, ls)
    offsets = np.cumsum([0] + [int(np.size(leaves[i])) for i in idx])
    slot = {i: k for k, i in enumerate(idx)}  # leaf index -> its block of the vector
    vector = jnp.concatenate([jnp.ravel(leaves[i]) for i in idx])
    rest = [x for i, x in enumerate(leaves) if i not in slot]

    def unpack(packed):
        vector, rest = packed
        others = iter(rest)
        out = [vector[offsets[slot[i]] : offsets[slot[i] + 1]].reshape(np.shape(x))
               if i in slot else next(others) for i, x in enumerate(leaves)]  # fmt: skip
        return jax.tree.unflatten(treedef, out)

    return (vector, rest), unpack


__all__ = ["pack_model"]
