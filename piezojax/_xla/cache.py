r"""JAX's persistent compilation cache: where it lives, turning it on, and what it did.

A compiled program is stored on disk under a key of its HLO, the compile options, the XLA flags
and the JAX/jaxlib versions, so that a later process compiling the same program (the same
config with other *values*: a seed, a gain, a plant; values are arguments of the jitted
functions, not constants) loads it instead of compiling again. A program whose shapes or static
settings change (``t_end``, ``dt``, the number of draws per chunk, the controller's kind) is a
new program and compiles once.

Like float64 and the small-loop flags, this is the user's choice: the library never turns it
on by itself. The CLI does (``enable_compile_cache`` before its first computation) unless given
``--no-compile-cache`` or the environment variable ``PIEZOJAX_NO_COMPILE_CACHE`` (any value but
"", "0"); ``PIEZOJAX_COMPILE_CACHE_DIR`` moves it (default ``default_cache_dir()``; a
``JAX_COMPILATION_CACHE_DIR`` already set is kept).

What can go wrong is never fatal: a directory that cannot be created or written gives one
``RuntimeWarning`` and the run goes on without the cache; an entry that cannot be read (a
truncated or corrupted file) is compiled again, as JAX does; a write that fails (a full disk) is
reported once (``CACHE_WARNING`` matches JAX's messages, so that the CLI folds them into one
line).

``CacheEvents`` counts what JAX reports through ``jax.monitoring`` (public API): compilations
that asked the cache, hits, and the time spans of tracing, lowering and compiling (their union is
a run's compile time, ``CacheEvents.compile_seconds``).
"""

from __future__ import annotations

import hashlib
import os
import pathlib
import pickle
import platform
import re
import tempfile
import threading
import time
import warnings

import jax
import jaxlib
import numpy as np
from jax.experimental import serialize_executable
from jax.experimental.compilation_cache import compilation_cache as _jax_cache

#: Environment variables: turn the CLI's cache off; put it somewhere else.
ENV_DISABLE = "PIEZOJAX_NO_COMPILE_CACHE"
ENV_DIR = "PIEZOJAX_COMPILE_CACHE_DIR"

#: What JAX's warnings about its persistent cache say (reads and writes that failed).
CACHE_WARNING = re.compile(r"persistent compilation cache", re.IGNORECASE)

#: ``jax.monitoring`` events (JAX's own names).
_REQUEST = "/jax/compilation_cache/compile_requests_use_cache"
_HIT = "/jax/compilation_cache/cache_hits"
_LOAD = "/piezojax/compile/executable_load_duration"
_COMPILE_SPANS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
    _LOAD,
)

#: Where ``compiled`` keeps whole executables (set by ``enable_compile_cache``; ``None``: off).
_executables: pathlib.Path | None = None


def default_cache_dir() -> pathlib.Path:
    """``$PIEZOJAX_COMPILE_CACHE_DIR``, else the directory JAX already has (``$JAX_COMPILATION_
    CACHE_DIR`` or ``jax.config``: a user's own choice is kept), else ``$XDG_CACHE_HOME/piezojax``,
    else ``~/.cache/piezojax`` (the XDG base-directory convention)."""
    if os.environ.get(ENV_DIR):
        return pathlib.Path(os.environ[ENV_DIR]).expanduser()
    if cache_dir():
        return pathlib.Path(cache_dir()).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = pathlib.Path(xdg).expanduser() if xdg else pathlib.Path.home() / ".cache"
    return base / "piezojax"


def disabled_by_env() -> bool:
    """Whether ``PIEZOJAX_NO_COMPILE_CACHE`` asks for no cache (set, and not "" or "0")."""
    return os.environ.get(ENV_DISABLE, "").strip() not in ("", "0")


def _writable(path: pathlib.Path) -> str | None:
    """``None`` if ``path`` is (or can be made) a directory we can write a file in, else why not."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".probe-"):
            pass
    except OSError as err:
        return f"{type(err).__name__}: {err.strerror or err}"
    return None


def enable_compile_cache(path: str | os.PathLike | None = None) -> pathlib.Path | None:
    """Turn JAX's persistent compilation cache on in ``path`` (default ``default_cache_dir()``)
    for every program (no minimum compile time or size), before the first computation.

    Returns the directory, or ``None`` (with one ``RuntimeWarning`` saying why) when it cannot be
    created or written: the process then compiles as without a cache."""
    path = default_cache_dir() if path is None else pathlib.Path(path).expanduser()
    why = _writable(path)
    if why is not None:
        warnings.warn(
            f"the compilation cache directory {path} is not writable ({why}); running without "
            f"it (set {ENV_DIR} to another directory, or {ENV_DISABLE}=1 to silence this)",
            RuntimeWarning,
            stacklevel=2,
        )
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    global _executables
    _executables = path / "piezojax-executables"
    return path


def disable_compile_cache() -> None:
    """Turn the persistent cache off for the compilations that follow (in this process)."""
    global _executables
    jax.config.update("jax_compilation_cache_dir", None)
    _executables = None


# --------------------------------------------------------------------------------------------
# Whole executables: a second run skips tracing and lowering too

_source_digest: str | None = None
_host_cpu: str | None = None
_loaded: dict = {}  # the programs ``compiled`` loaded or made in this process, by key


def source_digest() -> str:
    """sha256 of piezojax's own source files (paths and bytes): a changed line of the package
    is a new key, so that a stored executable never outlives the code that traced it."""
    global _source_digest
    if _source_digest is None:
        root = pathlib.Path(__file__).resolve().parents[1]
        h = hashlib.sha256()
        for f in sorted(root.rglob("*.py")):
            h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes() + b"\0")
        _source_digest = h.hexdigest()
    return _source_digest


def _aval(x) -> tuple:
    dtype = getattr(x, "dtype", None)
    return (np.shape(x), str(dtype) if dtype is not None else type(x).__name__,
            bool(getattr(x, "weak_type", False)))  # fmt: skip


def host_cpu() -> str:
    """The host CPU's model and instruction-set flags (``/proc/cpuinfo``; elsewhere the
    platform's processor): XLA:CPU compiles for the host, so a kept executable must not be
    loaded on another CPU (a home directory shared by a cluster's nodes)."""
    global _host_cpu
    if _host_cpu is None:
        found = {}
        try:
            with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
                for line in f:
                    k, _, v = line.partition(":")
                    k = k.strip()
                    if k in ("model name", "flags", "Features", "CPU part") and k not in found:
                        found[k] = " ".join(sorted(v.split()))
        except OSError:
            pass
        _host_cpu = repr(sorted(found.items())) if found else (
            f"{platform.machine()} {platform.processor()}")  # fmt: skip
    return _host_cpu


def executable_key(name: str, static, args: tuple) -> str:
    """The key of ``name``'s program for ``args``: the static description ``static`` (its repr),
    the arguments' tree, shapes, dtypes and weak types, the JAX/jaxlib versions, piezojax's
    source, ``XLA_FLAGS``, float64, the devices and the host CPU (``host_cpu``)."""
    leaves, tree = jax.tree.flatten(args)
    devices = jax.devices()
    material = repr((
        name, static, str(tree), [_aval(x) for x in leaves], jax.__version__,
        jaxlib.__version__, source_digest(), os.environ.get("XLA_FLAGS", ""),
        bool(jax.config.jax_enable_x64), devices[0].platform,
        tuple(d.device_kind for d in devices), jax.process_count(), host_cpu(),
    ))  # fmt: skip
    return hashlib.sha256(material.encode()).hexdigest()


def compiled(jitted, args: tuple, *, name: str, static, kwargs: dict | None = None):
    """``jitted`` compiled for ``args`` (and the static ``kwargs``), as a function of arguments
    of the same structure, shapes and dtypes; kept in the cache directory once
    ``enable_compile_cache`` has run, so that a later process loads the compiled program
    instead of tracing, lowering and compiling the loop again (the key: ``executable_key``;
    ``static`` describes what the trace depends on beyond ``args``, e.g. closed-over settings).

    What is kept is XLA's serialized executable (``jax.experimental.serialize_executable``,
    pickled): loading it skips the trace, the lowering and the cache key of JAX's own cache,
    which cost 0.6-0.7 s for the sweep's chunk program even when JAX's cache held its machine
    code (benchmarks/RESULTS.md, "Interactive speed"). Without the cache, or for a program over
    several devices or processes, this is ``jitted.lower(*args, **kwargs).compile()``; a program
    whose executable cannot be serialized is not kept, and an empty ``.unkept`` file makes later
    processes compile it through JAX's cache. An entry that cannot be
    read is compiled again and replaced, one that cannot be written is not kept (each warns,
    ``CACHE_WARNING``). Entries are pickles: the cache directory must be the user's own."""
    kwargs = kwargs or {}
    store = _executables
    if store is None or jax.process_count() > 1 or len(jax.devices()) > 1:
        return jitted.lower(*args, **kwargs).compile()
    leaves, tree = jax.tree.flatten(args)
    key = executable_key(name, (static, sorted(kwargs.items())), args)
    if key in _loaded:
        return _loaded[key]
    path = store / f"{name}-{key}.xla"
    jax.monitoring.record_event(_REQUEST)
    run = None
    if path.is_file():
        t0 = time.time()
        try:
            run = serialize_executable.deserialize_and_load(*pickle.loads(path.read_bytes()))
        except Exception as err:  # a truncated or corrupted entry, another XLA's format
            warnings.warn(f"Error reading persistent compilation cache entry {path.name}: "
                          f"{type(err).__name__}: {err}", RuntimeWarning, stacklevel=2)  # fmt: skip
        else:
            jax.monitoring.record_event_time_span(_LOAD, t0, time.time())
            jax.monitoring.record_event(_HIT)
    if run is None:
        flat = jax.jit(lambda *xs: jitted(*jax.tree.unflatten(tree, xs), **kwargs))
        unkept = path.with_suffix(".unkept")
        if unkept.is_file():  # it did not serialize before: JAX's own cache may hold it
            run = flat.lower(*leaves).compile()
        else:
            run = _compile_fresh(flat.lower(*leaves))
            _store(path, run, unkept)
    if len(_loaded) >= 32:
        _loaded.clear()
    _loaded[key] = lambda *a: run(*jax.tree.leaves(a))
    return _loaded[key]


def _compile_fresh(lowered):
    """``lowered.compile()`` by XLA itself, not loaded from JAX's persistent cache: an
    executable that XLA:CPU loaded from its serialized form serializes again without some of
    its kernels (the copy fails at run time with "Function ... not found"), so only freshly
    compiled ones are kept. JAX's cache is off for this one compilation (it decides once per
    process whether it is used, hence ``reset_cache`` on both sides)."""
    was = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    _jax_cache.reset_cache()
    try:
        return lowered.compile()
    finally:
        jax.config.update("jax_enable_compilation_cache", was)
        _jax_cache.reset_cache()


def active() -> bool:
    """Whether ``compiled`` keeps programs (``enable_compile_cache`` ran, and no
    ``disable_compile_cache`` since)."""
    return _executables is not None


def _store(path: pathlib.Path, run, unkept: pathlib.Path) -> None:
    """Write the compiled ``run``'s serialized executable atomically into ``path``; where it
    does not serialize, the empty file ``unkept`` says so to later processes, which then
    compile it as any program (through JAX's cache) instead of afresh every time."""
    try:
        data = pickle.dumps(serialize_executable.serialize(run))
    except Exception:  # an executable or a tree that does not serialize (e.g. constants)
        path, data = unkept, b""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}-")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    except OSError as err:  # a full disk, a directory made read-only since
        warnings.warn(f"Error writing persistent compilation cache entry {path.name}: "
                      f"{type(err).__name__}: {err.strerror or err}", RuntimeWarning,
                      stacklevel=3)  # fmt: skip


def cache_dir() -> str | None:
    """The directory JAX's persistent cache uses now (``None``: off)."""
    return jax.config.jax_compilation_cache_dir


class CacheEvents:
    """Counts of JAX's compilation events from ``start()`` on: ``requests`` (compilations that
    asked the persistent cache), ``hits`` (served from it) and the compile spans (trace, lower,
    compile), whose union is ``compile_seconds``. One instance listens at a time per process;
    the listeners are registered once and stay (JAX has no per-instance listener scope)."""

    _lock = threading.Lock()
    _active: CacheEvents | None = None
    _registered = False

    def __init__(self) -> None:
        self.requests = 0
        self.hits = 0
        self.spans: list[tuple[float, float]] = []

    @classmethod
    def _register(cls) -> None:
        if cls._registered:
            return
        jax.monitoring.register_event_listener(cls._on_event)
        jax.monitoring.register_event_time_span_listener(cls._on_span)
        cls._registered = True

    @classmethod
    def _on_event(cls, event: str, **kwargs) -> None:
        me = cls._active
        if me is None:
            return
        if event == _REQUEST:
            me.requests += 1
        elif event == _HIT:
            me.hits += 1

    @classmethod
    def _on_span(cls, event: str, start: float, end: float, **kwargs) -> None:
        me = cls._active
        if me is not None and event in _COMPILE_SPANS:
            me.spans.append((float(start), float(end)))

    def start(self) -> CacheEvents:
        """Listen from now on (replacing any other instance)."""
        with self._lock:
            self._register()
            type(self)._active = self
        return self

    def stop(self) -> None:
        with self._lock:
            if type(self)._active is self:
                type(self)._active = None

    def compile_seconds(self, within: tuple[float, float] | None = None) -> float:
        """The length of the union of the compile spans (``time.time()`` seconds), clipped to
        ``within = (start, end)`` where given: nested spans (a trace inside a trace) count once."""
        spans = sorted(self.spans)
        if within is not None:
            lo, hi = within
            spans = [(max(a, lo), min(b, hi)) for a, b in spans if b > lo and a < hi]
        total, end = 0.0, float("-inf")
        for a, b in spans:
            if b <= end:
                continue
            total += b - max(a, end)
            end = b
        return total

    def summary(self) -> dict:
        """``{"dir", "requests", "hits", "hit"}``: ``hit`` is whether the cache was on and served
        every compilation that asked it (``False`` where none asked or it was off)."""
        d = cache_dir()
        return dict(dir=d, requests=self.requests, hits=self.hits,
                    hit=d is not None and self.requests > 0 and self.hits == self.requests)  # fmt: skip


__all__ = [
    "CACHE_WARNING",
    "ENV_DIR",
    "ENV_DISABLE",
    "CacheEvents",
    "active",
    "cache_dir",
    "compiled",
    "default_cache_dir",
    "disable_compile_cache",
    "disabled_by_env",
    "enable_compile_cache",
    "executable_key",
    "source_digest",
]
