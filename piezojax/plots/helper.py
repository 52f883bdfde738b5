"""A second process that draws part of a command's figures while this one draws the rest.

matplotlib draws on one core and holds the GIL, so threads do not help; a process does, on a
machine with a second core. It is started when the command starts, imports matplotlib and
warms it up while this process parses, compiles and computes, and then draws the share it is
sent into the same (staging) directory. It imports piezojax's plotting modules without the
package's ``__init__`` (and so without JAX): it is ready in about a second.

Failures fall back to this process: if the helper cannot start, dies or reports an error, the
caller draws that share itself (``Share.result`` returns ``None``), so a real error in a figure
is raised where it always was. Ctrl-C: ``terminate_all`` ends every helper before the staged
outputs are discarded (``piezojax.cli.app``). ``PIEZOJAX_FIGURE_PROCESS=0`` turns it off.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import subprocess
import sys
import threading

#: Environment variable: ``0`` draws every figure in the command's own process.
ENV = "PIEZOJAX_FIGURE_PROCESS"

#: The helper's program: piezojax as a bare namespace (its ``__init__`` imports JAX), a warm-up,
#: then one call per request, ``(module, function, kwargs)`` in, ``(ok, value)`` out.
_BOOT = r"""
import importlib, importlib.util, pickle, sys, types
spec = importlib.util.find_spec("piezojax")
package = types.ModuleType("piezojax")
package.__path__ = list(spec.submodule_search_locations)
sys.modules["piezojax"] = package
requests, replies = sys.stdin.buffer, sys.stdout.buffer
sys.stdout = sys.stderr
try:
    from piezojax.plots import render
    render.warm_up()
except Exception:
    pass
while True:
    try:
        module, name, kwargs = pickle.load(requests)
    except EOFError:
        break
    try:
        reply = (True, getattr(importlib.import_module(module), name)(**kwargs))
    except BaseException as err:
        reply = (False, f"{type(err).__name__}: {err}")
    pickle.dump(reply, replies)
    replies.flush()
"""

_LIVE: list[subprocess.Popen] = []
_LOCK = threading.Lock()


class Share:
    """One request sent to the helper; ``result()`` waits for its value, or ``None`` where the
    helper failed (the caller then does the work itself). The helper answers in order: send the
    next request after this one's ``result()``."""

    def __init__(self, helper: FigureProcess, payload: bytes) -> None:
        self._helper = helper
        self._sent = threading.Event()
        self._ok = False
        # written from a thread: the helper may still be warming up, and a pipe holds 64 kB
        threading.Thread(target=self._send, args=(payload,), daemon=True).start()

    def _send(self, payload: bytes) -> None:
        try:
            self._helper._proc.stdin.write(payload)
            self._helper._proc.stdin.flush()
            self._ok = True
        except (OSError, ValueError):  # the helper is gone
            pass
        finally:
            self._sent.set()

    def result(self):
        self._sent.wait()
        if not self._ok:
            return None
        try:
            ok, value = pickle.load(self._helper._proc.stdout)
        except Exception:  # it died while drawing
            return None
        return value if ok else None


class FigureProcess:
    """The helper process (``start`` makes one, or returns ``None``)."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self._proc = proc

    def submit(self, module: str, function: str, **kwargs) -> Share:
        """Call ``module.function(**kwargs)`` in the helper (the arguments are pickled)."""
        return Share(self, pickle.dumps((module, function, kwargs)))

    def close(self) -> None:
        """End the helper: at once, since what it was sent has been answered or is no longer
        wanted (an error discards the outputs)."""
        with _LOCK:
            if self._proc in _LIVE:
                _LIVE.remove(self._proc)
        _end(self._proc)


def start() -> FigureProcess | None:
    """A helper process, or ``None`` where it is turned off (``PIEZOJAX_FIGURE_PROCESS=0``),
    the machine has one core, or it cannot be started."""
    if os.environ.get(ENV, "1") == "0" or (os.cpu_count() or 1) < 2:
        return None
    try:
        proc = subprocess.Popen([sys.executable, "-c", _BOOT], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)  # fmt: skip
    except OSError:
        return None
    with _LOCK:
        _LIVE.append(proc)
    return FigureProcess(proc)


def terminate_all() -> None:
    """Kill every helper still running and wait for it (Ctrl-C: before the staged outputs are
    discarded, so that none writes into a directory being removed)."""
    with _LOCK:
        live = list(_LIVE)
        _LIVE.clear()
    for proc in live:
        with contextlib.suppress(OSError):
            proc.kill()
    for proc in live:
        _end(proc)


def _end(proc: subprocess.Popen) -> None:
    """Kill ``proc`` unless it has ended, wait for it and close its pipes."""
    with contextlib.suppress(OSError):
        proc.kill()
    with contextlib.suppress(Exception):
        proc.wait(timeout=2.0)
    for pipe in (proc.stdin, proc.stdout):
        with contextlib.suppress(Exception):
            pipe.close()
