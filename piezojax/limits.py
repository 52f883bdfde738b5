"""Bounds on what a run may allocate and how long it may run unannounced.

Every command estimates the memory of the arrays it will hold (a simulated trajectory, the
per-scenario results of a sweep, the scenario sets and history of a tuning run, the starts of an
attack) before allocating any of it, and refuses with one line that names the key, the estimate
and what to do instead (``TooLarge``, a ``ValueError``) when the estimate exceeds
``MEMORY_FRACTION`` of the memory this process can still get (``available_memory``). A run whose
memory is bounded but whose projected time exceeds ``LONG_RUN_S`` says so, with the estimate,
as soon as it can measure its own rate (a Python warning: the CLI prints it as one line).

The estimates are upper bounds of the arrays' sizes (counted, not measured) times the copies the
code makes of them; they do not count the fixed cost of compilation (a few hundred MB).
"""

from __future__ import annotations

import math
import os
import resource
import warnings

#: A run may plan to use at most this fraction of ``available_memory()`` (the rest is the
#: margin for what the estimates leave out: compiled programs, Python objects, other processes).
MEMORY_FRACTION = 0.8
#: A run projected to take longer than this [s] is announced with its estimated duration.
LONG_RUN_S = 600.0
#: Scan steps and scenario indices are int32: the largest count either may reach.
INT32_MAX = 2**31 - 1
#: Estimates below this many bytes are accepted without reading the system's memory.
_SMALL = 64 * 2**20


class TooLarge(ValueError):
    """A run whose memory (or size) cannot be met; the message names the key and the remedy."""


def _meminfo_available() -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` [bytes] (Linux), else ``None``."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _cgroup_available() -> int | None:
    """What the cgroup (v2) memory limit leaves [bytes], ``None`` without a limit."""
    try:
        with open("/sys/fs/cgroup/memory.max") as f:
            limit = f.read().strip()
        if limit == "max":
            return None
        with open("/sys/fs/cgroup/memory.current") as f:
            return max(int(limit) - int(f.read().strip()), 0)
    except (OSError, ValueError):
        return None


def _address_space_available() -> int | None:
    """What ``ulimit -v`` (RLIMIT_AS) leaves of this process's address space [bytes]."""
    try:
        soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    except (OSError, ValueError):
        return None
    if soft == resource.RLIM_INFINITY:
        return None
    size = 0
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmSize:"):
                    size = int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return max(int(soft) - size, 0)


def available_memory() -> int | None:
    """The memory [bytes] this process can still allocate: the physical memory available
    (``MemAvailable``, which counts reclaimable page cache; where it cannot be read, the free
    pages of ``os.sysconf``), capped by a cgroup memory limit and by ``ulimit -v``. ``None`` when
    none of these can be read."""
    candidates = []
    avail = _meminfo_available()
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError, AttributeError):
            avail = None
    for x in (avail, _cgroup_available(), _address_space_available()):
        if x is not None:
            candidates.append(int(x))
    return min(candidates) if candidates else None


def fmt_bytes(n: float) -> str:
    """``n`` bytes in B, kB, MB, GB, TB, PB or EB (powers of 1000), three digits."""
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1000:
            return f"{n:.3g} {unit}"
        n /= 1000
    return f"{n:.3g} EB"


def fmt_duration(s: float) -> str:
    """``s`` seconds as seconds, minutes, hours, days or years (three digits)."""
    for unit, size in (("years", 365.25 * 86400), ("days", 86400), ("h", 3600), ("min", 60)):
        if s >= size:
            return f"{s / size:.3g} {unit}"
    return f"{s:.3g} s"


def check_memory(estimate: float, what: str, remedy: str, available: int | None = None) -> None:
    """Raise ``TooLarge`` if ``estimate`` [bytes] exceeds ``MEMORY_FRACTION`` of the memory
    available (``available``, default ``available_memory()``). The message is ``what`` (naming
    the key and its value), the estimate, the memory, then ``remedy``."""
    if not math.isfinite(estimate):
        raise TooLarge(f"{what} needs more memory than can be counted; {remedy}")
    if estimate <= _SMALL and available is None:
        return
    avail = available_memory() if available is None else available
    if avail is None:
        return
    if estimate > MEMORY_FRACTION * avail:
        raise TooLarge(
            f"{what} needs about {fmt_bytes(estimate)} of memory, more than the "
            f"{fmt_bytes(MEMORY_FRACTION * avail)} a run may use here "
            f"({MEMORY_FRACTION:.0%} of the {fmt_bytes(avail)} available); {remedy}"
        )


def check_int32(count: int, what: str, remedy: str) -> None:
    """Raise ``TooLarge`` if ``count`` exceeds what an int32 index holds."""
    if count > INT32_MAX:
        raise TooLarge(f"{what} exceeds the {INT32_MAX} that an int32 index holds; {remedy}")


class Eta:
    """Announces, once, a run projected to take longer than ``bound`` [s]: call
    ``update(done, total, elapsed)`` as the work proceeds (``elapsed`` [s] the time ``done``
    units took); the first time the projection ``(total - done) * elapsed / done`` exceeds the
    bound, a ``UserWarning`` names the projection, the rate and ``remedy``."""

    def __init__(self, what: str, remedy: str, bound: float | None = None, unit: str = "") -> None:
        self.what, self.remedy, self.unit = what, remedy, unit
        self.bound = LONG_RUN_S if bound is None else bound
        self.announced = False

    def update(self, done: float, total: float, elapsed: float) -> float | None:
        """The projected remaining time [s] (``None`` before any unit is done)."""
        if done <= 0 or elapsed <= 0:
            return None
        rate = done / elapsed
        left = (total - done) / rate
        if not self.announced and left > self.bound:
            self.announced = True
            warnings.warn(
                f"{self.what} will take about {fmt_duration(left)} more at {rate:.3g} "
                f"{self.unit}/s; {self.remedy}",
                UserWarning,
                stacklevel=2,
            )
        return left
