r"""XLA:CPU's small-loop kernels: one process-wide setting that makes the loop of a small batch
one kernel instead of hundreds of dispatched thunks per step.

XLA:CPU runs a compiled program as a sequence of *thunks* (one per fused loop, conditional,
copy, ...) and pays a dispatch for each. A ``while`` loop whose body moves few bytes per
iteration is instead compiled into one kernel (its ``SmallWhileLoopHoistingPass``: the loop
becomes a ``call`` tagged ``xla_cpu_small_call``) in which a fused loop costs what its arithmetic
does. XLA's own byte threshold for that pass is so small that the closed loop's scan never
qualifies. The threshold is a backend option, ``xla_cpu_small_while_loop_byte_threshold``, which
XLA reads from ``XLA_FLAGS`` once, when JAX starts its CPU backend; it cannot be set per
compilation (the compile options do not take map-valued options).

``SMALL_LOOP_BYTES`` is chosen so that the forward scan of a batch of up to about 200 scenarios
becomes one kernel, and wider batches, where the thunks run independent loops on both cores and
were faster, keep the thunks; a gradient's loops move more per step and keep the thunks too
(docs/performance.md; the measurements are in benchmarks/RESULTS.md, "XLA:CPU's small-loop
kernels").

Like float64, this is the user's choice and the library never sets it on import: the CLI, the
experiments and the test suite call ``use_small_loops`` before their first computation, and a
Python user can do the same (or set ``XLA_FLAGS`` before starting Python). A value already in
``XLA_FLAGS`` is left as it is.
"""

from __future__ import annotations

import os
import re
import warnings

from piezojax._xla import internals

#: the byte threshold ``use_small_loops`` sets: forward loops of up to ~200 scenarios become kernels
SMALL_LOOP_BYTES = 1_000_000
OPTION = "xla_cpu_small_while_loop_byte_threshold"


def small_loop_threshold(flags: str | None = None) -> int | None:
    """The small-loop byte threshold that ``flags`` (default: the ``XLA_FLAGS`` environment
    variable) sets, or ``None`` where it sets none (XLA's own default then applies)."""
    flags = os.environ.get("XLA_FLAGS", "") if flags is None else flags
    found = re.findall(rf"(?:^|[\s,=\"']){OPTION}=(-?\d+)", flags)
    return int(found[-1]) if found else None


def small_loops_active(flags: str | None = None) -> bool:
    """Whether ``flags`` (default ``XLA_FLAGS``) turn XLA:CPU's small-loop kernels on for the
    closed loop's scan: a threshold of at least 100 kB, at which one scenario's simulation and
    its gradient's loops become kernels. What the forward-sensitivity width of
    ``gradients.Auto`` follows (``gradients.strategy.small_loops``)."""
    threshold = small_loop_threshold(flags)
    return threshold is not None and threshold >= 100_000


def _backend_started() -> bool:
    return internals.backends_are_initialized()


def use_small_loops(threshold: int = SMALL_LOOP_BYTES) -> bool:
    """Add ``--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=<threshold>``
    to ``XLA_FLAGS``, unless it already sets that option or any other backend extra option
    (which a second ``--xla_backend_extra_options`` would replace). Returns whether the
    threshold in effect is ``threshold``.

    Call it before the first JAX computation (importing JAX is fine): XLA reads the flags once,
    when the CPU backend starts. Called later it changes nothing and warns.
    """
    if isinstance(threshold, bool) or not isinstance(threshold, int) or threshold < 0:
        raise ValueError(f"threshold must be an integer >= 0 [bytes], got {threshold!r}")
    flags = os.environ.get("XLA_FLAGS", "")
    current = small_loop_threshold(flags)
    if current is not None:
        return current == threshold
    if "xla_backend_extra_options" in flags:
        return False  # the user's own extra options: appending ours would replace them
    if _backend_started():
        warnings.warn(
            "piezojax.use_small_loops() came after the first JAX computation, so XLA has already "
            "read its flags and this process keeps the per-thunk loop (3-4x slower at batch 1); "
            "call it before the first computation, or start Python with "
            f"XLA_FLAGS=--xla_backend_extra_options={OPTION}={threshold}",
            RuntimeWarning,
            stacklevel=2,
        )
        return False
    os.environ["XLA_FLAGS"] = f"{flags} --xla_backend_extra_options={OPTION}={threshold}".strip()
    return True


__all__ = ["SMALL_LOOP_BYTES", "small_loop_threshold", "small_loops_active", "use_small_loops"]
