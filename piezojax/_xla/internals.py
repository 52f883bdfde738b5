"""Thin wrappers for the JAX internals that the gradient code uses (tested range: ``_xla``).

Each wrapper names what it is for, so that a change of JAX's internals is fixed here once.
"""

from __future__ import annotations

import jax.core
from jax.extend.core import jaxpr_as_fun as _jaxpr_as_fun
from jax.interpreters import partial_eval as pe


def is_tracer(x) -> bool:
    """Whether ``x`` is a tracer (a value under ``jit``, ``vmap``, ``grad``), not concrete."""
    return isinstance(x, jax.core.Tracer)


def jaxpr_as_fun(closed):
    """The function that evaluates the closed jaxpr ``closed`` (``jax.make_jaxpr``'s result)."""
    return _jaxpr_as_fun(closed)


def inputs_read(jaxpr, used_outputs: list[bool]) -> list[bool]:
    """For each input of ``jaxpr`` (an open jaxpr: ``closed.jaxpr``), whether the outputs that
    ``used_outputs`` marks read it (dead-code elimination of the others)."""
    return pe.dce_jaxpr(jaxpr, used_outputs)[1]


def backends_are_initialized() -> bool:
    """Whether JAX has started a backend (and so XLA has read ``XLA_FLAGS``); ``False`` on a
    JAX without the query."""
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # a JAX without the query: assume it has not
        return False


__all__ = ["backends_are_initialized", "inputs_read", "is_tracer", "jaxpr_as_fun"]
