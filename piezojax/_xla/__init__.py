"""Private: compiler-specific machinery and every use of JAX's internals.

What lives here: the fusion barrier with its batching, JVP and transpose rules (``barrier``),
XLA:CPU's small-loop flags (``flags``), the persistent compilation cache and its store of
exported programs (``cache``), and thin wrappers for the internals the gradient code
needs (``internals``: tracers, jaxprs, dead-code elimination). Nothing outside this package
imports ``jax.interpreters``, ``jax.extend``, ``jax._src`` or ``jax.core``; the physics modules
(``piezojax.models``, ``piezojax.sim.loop``) import nothing from here.

Tested with JAX 0.8.1 up to, not including, 0.11 (``pyproject.toml``: ``jax>=0.8.1,<0.11``).
Those internals change between releases without notice, so a JAX outside that range gets a
``RuntimeWarning`` on import (not an error: the code may well still work).
"""

from __future__ import annotations

import re
import warnings

import jax

#: the JAX releases this layer was tested with: ``TESTED_JAX[0] <= version < TESTED_JAX[1]``
TESTED_JAX = ((0, 8, 1), (0, 11, 0))


def _version(text: str) -> tuple[int, ...]:
    """``"0.10.2"`` -> ``(0, 10, 2)``; a suffix (``rc1``, ``.dev…``) ends the number."""
    parts = []
    for piece in text.split(".")[:3]:
        m = re.match(r"\d+", piece)
        if m is None:
            break
        parts.append(int(m.group()))
    return tuple(parts + [0] * (3 - len(parts)))


def check_jax_version(version: str = jax.__version__) -> bool:
    """Whether ``version`` lies in ``TESTED_JAX``; warn (``RuntimeWarning``) where it does not."""
    low, high = TESTED_JAX
    ok = low <= _version(version) < high
    if not ok:
        warnings.warn(
            f"piezojax was tested with JAX >= {'.'.join(map(str, low))}, < "
            f"{'.'.join(map(str, high))}; this is JAX {version}, whose internals (fusion "
            "barrier, forward sensitivities: piezojax._xla) may differ",
            RuntimeWarning,
            stacklevel=2,
        )
    return ok


check_jax_version()
