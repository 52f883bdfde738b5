"""The command line: ``piezojax <subcommand> ...`` (the only module that touches ``argparse``, the
layout of output directories and float64 enabling).

Every subcommand is one function ``run(args) -> int`` registered with ``@subcommand(name, help,
*arguments)``; the arguments are ``arg(...)`` specs (shared ones: ``CONFIG``, ``OUT``, ``FORCE``).
``main`` builds the parser from the registry, runs the chosen function and turns the expected
failures into one line on stderr: ``piezojax: error: <what is wrong and how to fix it>`` with exit
code 2 (usage, configuration, files) or 1 (the simulation diverged). Python warnings raised while
a subcommand runs (S not positive definite, B <= |Gamma|, ...) are printed as one line each,
``piezojax: warning: <message>``.

The subcommands live one per module (``simulate``, ``sweep`` and ``attack``, ``fit`` and
``predict``, ``tune``, ``compare``, ``export``); importing them registers them. Their shared
helpers are in ``piezojax.cli.common``."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
from collections.abc import Sequence
from typing import NoReturn

from piezojax import __version__
from piezojax._xla.flags import use_small_loops

# Importing a subcommand's module registers it; this order is the order of --help.
from piezojax.cli import simulate  # noqa: F401

# isort: split
from piezojax.cli import sweep  # noqa: F401

# isort: split
from piezojax.cli import identify  # noqa: F401

# isort: split
from piezojax.cli import tune  # noqa: F401

# isort: split
from piezojax.cli import compare  # noqa: F401

# isort: split
from piezojax.cli import export  # noqa: F401

# isort: split
from piezojax.cli.common import (
    EXIT_DIVERGED,
    EXIT_INTERRUPTED,
    EXIT_USAGE,
    NO_COMPILE_CACHE,
    PROG,
    SUBCOMMANDS,
    error,
    reported_warnings,
    start_compile_cache,
    warm_up_figures,
)
from piezojax.config.common import ConfigError
from piezojax.io import OutputExistsError, discard_all, remove_recreated
from piezojax.plots import helper as figure_helper
from piezojax.sim.diagnostics import SimulationDiverged


class _Parser(argparse.ArgumentParser):
    """argparse with usage errors as one line, like every other error of the CLI."""

    def error(self, message: str):
        error(f"{message} (see '{self.prog} --help')")
        raise SystemExit(EXIT_USAGE)


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``piezojax`` with one sub-parser per registered subcommand."""
    parser = _Parser(
        prog=PROG,
        description="Differentiable simulator of a piezoelectric actuator with Bouc-Wen "
        "hysteresis under barrier-Lyapunov saturated force control (Flores & Rakotondrabe, "
        "IEEE L-CSS 2023).",
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for cmd in SUBCOMMANDS.values():
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.run.__doc__ or cmd.help)
        for a in (*cmd.arguments, NO_COMPILE_CACHE):
            p.add_argument(*a.flags, **a.kwargs)
        p.set_defaults(_run=cmd.run)
    return parser


def _run(args: argparse.Namespace) -> int:
    """Run the chosen subcommand and turn its expected failures into one line and an exit code;
    a staged output directory that was not committed is discarded."""
    try:
        with reported_warnings():
            start_compile_cache(args)
            warm_up_figures(args)
            return args._run(args)
    except SimulationDiverged as err:
        error(err)
        return EXIT_DIVERGED
    except (ConfigError, OutputExistsError, ValueError) as err:
        error(err)
        return EXIT_USAGE
    except OSError as err:  # FileNotFoundError, PermissionError, ... on a path the user gave
        where = f": {err.filename}" if err.filename else ""
        error(f"{err.strerror or err}{where}")
        return EXIT_USAGE
    finally:
        discard_all()


def _interrupted(worker: threading.Thread) -> None:
    """Ctrl-C: discard the staged outputs, print one line and end the process with 130 at once.

    The process ends with ``os._exit``: the worker thread may be inside XLA (compiling or
    running), where neither a Python exception nor the interpreter's shutdown can stop it safely
    (a normal exit there can crash in XLA's threads)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        figure_helper.terminate_all()  # no helper may write into what is discarded next
        discard_all(closing=True)
        # a write already past its checks may still make the directory again: give the worker
        # a moment to fail on the missing directory, then remove what it made
        worker.join(0.2)
        remove_recreated()
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        tty = getattr(sys.stderr, "isatty", lambda: False)()
        print(("\n" if tty else "") + f"{PROG}: error: interrupted", file=sys.stderr, flush=True)
    finally:
        os._exit(EXIT_INTERRUPTED)


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``piezojax`` with ``argv`` (default ``sys.argv[1:]``); return the exit code.

    The subcommand runs in a worker thread while the main thread waits for it, so that Ctrl-C is
    handled at once, whatever the worker is doing (``_interrupted``)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # --help, --version, or a usage error already printed
        return exit_.code if isinstance(exit_.code, int) else EXIT_USAGE
    if getattr(args, "_run", None) is None:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    use_small_loops()  # XLA:CPU's one-kernel loops, before the first computation (piezojax._xla.flags)
    if threading.current_thread() is not threading.main_thread():
        return _run(args)  # no signals to handle off the main thread
    result: list[int] = []
    failure: list[BaseException] = []

    def work() -> None:
        try:
            result.append(_run(args))
        except BaseException as err:  # an unexpected error: re-raised in the main thread
            failure.append(err)

    worker = threading.Thread(target=work, name=f"{PROG}-{args.command}", daemon=True)
    try:
        worker.start()
        while worker.is_alive():
            worker.join(0.05)
    except KeyboardInterrupt:
        _interrupted(worker)
    if failure:
        raise failure[0]
    return result[0]


def console(argv: Sequence[str] | None = None) -> NoReturn:
    """The ``piezojax`` script and ``python -m piezojax``: ``main``, then end the process at once
    with its exit code, stdout and stderr flushed. Every output file is complete and closed by
    then (``piezojax.io``); what is skipped is the interpreter's teardown of JAX's backend, a
    few tenths of a second per command. A ``--distributed`` run exits normally, so that its
    client leaves the coordination service in order."""
    code = main(argv)
    args = sys.argv[1:] if argv is None else list(argv)
    if "--distributed" in args:
        raise SystemExit(code)
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)
