"""The one decorator that turns a frozen dataclass into a JAX pytree.

Fields are pytree leaves (arrays) unless declared with ``static_field()``, in which case they are
hashable metadata that becomes part of the ``jit`` cache key (dynamax/equinox style).
"""

from __future__ import annotations

import dataclasses
from typing import TypeVar

import jax

T = TypeVar("T")


def pytree_dataclass(cls: type[T]) -> type[T]:
    """Make ``cls`` a frozen dataclass registered as a pytree node."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    return jax.tree_util.register_dataclass(cls)


def static_field(**kwargs):
    """A dataclass field that is static metadata (part of the treedef, not a leaf)."""
    return dataclasses.field(metadata=dict(static=True), **kwargs)


replace = dataclasses.replace
