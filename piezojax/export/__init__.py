"""C99 from jaxprs: the emitter behind ``piezojax export`` (issue 21, section 3).

``emit_function`` and ``emit_statements`` (``piezojax.export.emit``) turn a traced JAX function
of scalars and small static arrays into dependency-free C; ``count_flops`` (``flops``) counts
its floating-point operations per call; ``rounding`` bounds how far the C (libm) and XLA may
differ on a function; ``compiler`` builds the C with the system's compiler and loads it through
ctypes for back-to-back tests.
"""

from piezojax.export._c import ExportError
from piezojax.export.emit import (
    CBody,
    CFunction,
    CLeaf,
    emit_function,
    emit_statements,
    leaf_exprs,
    struct_layout,
    struct_typedef,
    supported_primitives,
)
from piezojax.export.flops import count_flops, flop_counts

__all__ = [
    "CBody",
    "CFunction",
    "CLeaf",
    "ExportError",
    "count_flops",
    "emit_function",
    "emit_statements",
    "flop_counts",
    "leaf_exprs",
    "struct_layout",
    "struct_typedef",
    "supported_primitives",
]
