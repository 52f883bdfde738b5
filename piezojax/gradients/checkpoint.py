r"""Rematerialisation and checkpointing of the loop's scan (``Reverse(remat, checkpoint)``).

``rematerialize(step, mode)`` wraps one step in ``jax.checkpoint``: reverse mode stores the
step's arguments and recomputes the rest. ``checkpointed_scan`` scans blocks of
$\lceil\sqrt N\rceil$ steps, each ``jax.checkpoint``-ed: reverse mode stores the loop state at
block starts only and recomputes each block once, $O(\sqrt N)$ states for $N$ steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp


def rematerialize(step: Callable, mode: str) -> Callable:
    """``step`` under ``jax.checkpoint``. Inside a scan, CSE cannot merge the recomputation
    away, so JAX's barrier against it is optional (jax.checkpoint docs): it is dropped for the
    paper mode, whose gradient is cheaper without it, and kept for the sampled mode, whose
    gradient is dearer without it (benchmarks/RESULTS.md, "Rematerialisation barrier")."""
    return jax.checkpoint(step, prevent_cse=mode != "paper")


def checkpoint_block(n_steps: int) -> int:
    """Steps per checkpointed block of ``Reverse(checkpoint=True)``: $\\lceil\\sqrt{N}\\rceil$."""
    return max(1, math.isqrt(max(n_steps - 1, 0)) + 1)


def checkpointed_scan(body, carry, xs, n_steps: int):
    """``lax.scan(body, carry, xs)`` as a scan over ``jax.checkpoint``-ed blocks of
    b = ``checkpoint_block(n_steps)`` steps (and one shorter block for the remainder): reverse
    mode stores the loop state at block starts only and recomputes each block once, so it holds
    O(N/b + b) states for N steps instead of N."""
    b = checkpoint_block(n_steps)
    n_blocks, rest = divmod(n_steps, b)

    @jax.checkpoint
    def block(c, x):
        return jax.lax.scan(body, c, x)

    main = jax.tree.map(lambda a: a[: n_blocks * b].reshape((n_blocks, b) + a.shape[1:]), xs)
    carry, out = jax.lax.scan(block, carry, main)
    out = jax.tree.map(lambda a: a.reshape((n_blocks * b,) + a.shape[2:]), out)
    if rest:
        carry, tail = block(carry, jax.tree.map(lambda a: a[n_blocks * b :], xs))
        out = jax.tree.map(lambda a, t: jnp.concatenate([a, t]), out, tail)
    return carry, out


__all__ = ["checkpoint_block", "checkpointed_scan", "rematerialize"]
