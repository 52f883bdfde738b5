"""Where a command's time goes: ``run.timings`` of every summary JSON, and the compile cache.

``Timings`` splits a command's wall time [s] into the phases

``import``   from the start of ``import piezojax`` to the command's start (the interpreter's own
             start-up, a few tens of ms, is not counted);
``parse``    reading and checking the configuration and the inputs, and staging ``DIR``;
``compile``  tracing, lowering and compiling JAX programs (or loading them from the persistent
             compilation cache), wherever it happens: the union of JAX's compile spans
             (``piezojax._xla.cache.CacheEvents``), taken out of the phase it fell in;
``compute``  running them (simulations, sweeps, fits, tuning), less the compile inside;
``write``    the CSV, TOML and JSON files (the summary JSON's own write comes after its
             timings were taken: a few ms);
``figures``  rendering the PNG figures (the simulations a figure needs are ``compute``);

and ``total`` from the start of the import to the summary. ``compile_cache`` says whether the
persistent cache was on (``dir``) and served every compilation that asked it (``hit``).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

from piezojax import _clock
from piezojax._xla.cache import CacheEvents

PHASES = ("import", "parse", "compile", "compute", "write", "figures")


class Timings:
    """The phases of one command (module docstring); ``phase(name)`` times a block."""

    def __init__(self, started: float | None = None) -> None:
        self.started = _clock.STARTED if started is None else started
        self.command_start = time.time()
        self.spans: list[tuple[str, float, float]] = []
        self.events = CacheEvents().start()

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        """Time the block as phase ``name`` (one of ``PHASES`` but ``import``/``compile``)."""
        if name not in PHASES[1:] or name == "compile":
            raise ValueError(f"unknown phase {name!r}; one of parse, compute, write, figures")
        t0 = time.time()
        try:
            yield
        finally:
            self.spans.append((name, t0, time.time()))

    def as_dict(self) -> dict[str, float]:
        """Seconds per phase (``PHASES``) and ``total``, rounded to the millisecond."""
        out = dict.fromkeys(PHASES, 0.0)
        out["import"] = self.command_start - self.started
        for name, t0, t1 in self.spans:
            c = self.events.compile_seconds((t0, t1))
            out[name] += (t1 - t0) - c
            out["compile"] += c
        out["total"] = time.time() - self.started
        return {k: round(v, 3) for k, v in out.items()}

    def cache(self) -> dict:
        """The persistent compilation cache: ``dir`` (``None``: off), ``requests``, ``hits``,
        ``hit``."""
        return self.events.summary()

    def record(self, run: dict) -> dict:
        """``run`` with ``timings`` and ``compile_cache`` added (returned, changed in place)."""
        run["timings"] = self.as_dict()
        run["compile_cache"] = self.cache()
        return run


__all__ = ["PHASES", "Timings"]
