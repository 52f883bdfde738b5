"""The command line: ``piezojax <subcommand> ...`` (the only module that touches ``argparse``, the
layout of output directories and float64 enabling).

Every subcommand is one function ``run(args) -> int`` registered with ``@subcommand(name, help,
*arguments)``; the arguments are ``arg(...)`` specs (shared ones: ``CONFIG``, ``OUT``, ``FORCE``).
``main`` builds the parser from the registry, runs the chosen function and turns the expected
failures into one line on stderr: ``piezojax: error: <what is wrong and how to fix it>`` with exit
code 2 (usage, configuration, files) or 1 (the simulation diverged). Python warnings raised while
a subcommand runs (S not positive definite, B <= |Gamma|, ...) are printed as one line each,
``piezojax: warning: <message>``.

Subcommands:

``simulate CONFIG.toml --out DIR [--force]``
    One closed-loop run. Writes ``DIR/trajectory.csv`` (every signal of ``SIGNAL_NAMES``, t first),
    ``DIR/metrics.json`` (``trajectory_metrics`` plus a ``run`` block), ``DIR/config.toml`` (the
    input file, verbatim) and the figures of ``piezojax.plots.plot_simulation``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import pathlib
import signal
import sys
import threading
import time
import tomllib
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import jax
import numpy as np

from piezojax import __version__
from piezojax._xla.flags import use_small_loops
from piezojax.config.simulation import Config, ConfigError, load_config
from piezojax.io import (
    OutputDir,
    OutputExistsError,
    closing,
    discard_all,
    remove_recreated,
    write_bytes,
    write_csv,
    write_json,
)
from piezojax.sim.loop import SIGNAL_NAMES, SimulationDiverged, simulate
from piezojax.sim.metrics import trajectory_metrics

PROG = "piezojax"

#: Exit codes.
EXIT_OK, EXIT_DIVERGED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


# --------------------------------------------------------------------------------------------
# The registry of subcommands


@dataclasses.dataclass(frozen=True)
class Argument:
    """One ``add_argument`` call, kept as data so that subcommands can share arguments."""

    flags: tuple[str, ...]
    kwargs: dict[str, Any]


def arg(*flags: str, **kwargs: Any) -> Argument:
    """An argument spec: the same signature as ``argparse.ArgumentParser.add_argument``."""
    return Argument(flags, kwargs)


@dataclasses.dataclass(frozen=True)
class Subcommand:
    """A registered subcommand: its name, one-line help, arguments and function."""

    name: str
    help: str
    arguments: tuple[Argument, ...]
    run: Callable[[argparse.Namespace], int]


SUBCOMMANDS: dict[str, Subcommand] = {}


def subcommand(name: str, help: str, *arguments: Argument):
    """Register ``run(args) -> int`` as ``piezojax <name>`` (the function's docstring is the
    subcommand's ``--help`` description)."""

    def register(run: Callable[[argparse.Namespace], int]):
        if name in SUBCOMMANDS:
            raise ValueError(f"subcommand {name!r} registered twice")
        SUBCOMMANDS[name] = Subcommand(name, help, tuple(arguments), run)
        return run

    return register


def path_arg(text: str) -> pathlib.Path:
    """An argparse ``type`` for paths that refuses the empty string (``Path("")`` is ``.``)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("an empty path; give a file or directory name")
    return pathlib.Path(text)


CONFIG = arg("config", type=path_arg, metavar="CONFIG.toml", help="the TOML configuration")
OUT = arg("--out", "-o", type=path_arg, required=True, metavar="DIR",
          help="output directory, written when the run is complete (refused if it exists and "
          "is not empty, unless --force)")  # fmt: skip
FORCE = arg("--force", action="store_true",
            help="replace an existing output directory that piezojax wrote (never another "
            "directory, the current one or one that holds an input)")  # fmt: skip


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
        for a in cmd.arguments:
            p.add_argument(*a.flags, **a.kwargs)
        p.set_defaults(_run=cmd.run)
    return parser


# --------------------------------------------------------------------------------------------
# Helpers shared by subcommands


def error(message: str) -> None:
    """Print ``piezojax: error: <message>`` as one line on stderr (nothing once interrupted:
    the worker's failure to write into a discarded directory is not news)."""
    if closing():
        return
    print(f"{PROG}: error: {_one_line(message)}", file=sys.stderr)


def warn(message: str) -> None:
    """Print ``piezojax: warning: <message>`` as one line on stderr (nothing once interrupted)."""
    if closing():
        return
    print(f"{PROG}: warning: {_one_line(message)}", file=sys.stderr)


def _one_line(message: str) -> str:
    return " ".join(str(message).split())


@contextlib.contextmanager
def reported_warnings() -> Iterator[None]:
    """Print each distinct Python warning raised inside the block as one line on stderr, as it
    is raised (so a warning from the configuration appears before the results it qualifies)."""
    seen: set[str] = set()

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        text = _one_line(str(message))
        if text not in seen:
            seen.add(text)
            warn(text)

    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = show
        yield


def peek_dtype(path: pathlib.Path) -> str:
    """``[simulation] dtype`` of a TOML file without validating it (default "float64"; a file
    that cannot be read is left to ``load_config`` to report)."""
    try:
        raw = tomllib.loads(pathlib.Path(path).read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return "float64"
    sim = raw.get("simulation", {})
    dtype = sim.get("dtype", "float64") if isinstance(sim, dict) else "float64"
    return dtype if isinstance(dtype, str) else "float64"


def load(path: pathlib.Path) -> Config:
    """Load a configuration, enabling float64 in JAX first when the file asks for it."""
    if peek_dtype(path) == "float64" and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    return load_config(path)


def output_dir(args: argparse.Namespace, *inputs: pathlib.Path | None) -> OutputDir:
    """The staged output directory of ``args.out`` (``args.force``), checked and created before
    any work is done (``piezojax.io.OutputDir``): the run writes into it and commits it last."""
    return OutputDir(args.out, force=args.force, inputs=[p for p in inputs if p is not None],
                     note=f"command: {args.command}\npiezojax: {__version__}\n")  # fmt: skip


def _scalar(x) -> Any:
    return np.asarray(x).item()


# --------------------------------------------------------------------------------------------
# Subcommands


@subcommand("simulate", "simulate one closed-loop run from a TOML config", CONFIG, OUT, FORCE)
def run_simulate(args: argparse.Namespace) -> int:
    """Simulate the closed loop described by CONFIG.toml and write into DIR: trajectory.csv
    (every signal, t first), metrics.json (figures of merit and a run block), config.toml (a
    verbatim copy of the input) and PNG figures."""
    from piezojax.plots import (
        simulation as plots,  # matplotlib is imported only by the subcommands that draw
    )

    config = load(args.config)
    source = pathlib.Path(args.config).read_bytes()  # copied verbatim into DIR/config.toml
    staged = output_dir(args, args.config)
    s = config.settings
    start = time.perf_counter()
    traj = simulate(config.params, config.scenario, s)
    signals = {k: np.asarray(traj.signals[k]) for k in SIGNAL_NAMES if k in traj.signals}
    wall = time.perf_counter() - start
    ctl = config.params.controller
    metrics = {k: _scalar(v) for k, v in trajectory_metrics(traj, ctl.l).items()}

    out = staged.path
    write_csv(out / "trajectory.csv", signals)
    run = dict(
        command="simulate", config=str(args.config), mode=s.mode, method=s.method, dt=s.dt,
        Ts=s.period, t_end=s.t_end, dtype=config.dtype, controller=ctl.kind,
        feedback=ctl.feedback, n_samples=int(signals["t"].size), wall_time_s=wall,
        piezojax_version=__version__, jax_version=jax.__version__,
    )  # fmt: skip
    write_json(out / "metrics.json", dict(metrics, run=run))
    write_bytes(out / "config.toml", source)
    figures = plots.plot_simulation(
        signals, out, l=float(ctl.l), M1=float(ctl.M1), M2=float(ctl.M2),
        title=f"{pathlib.Path(args.config).stem}: {ctl.kind}, {s.mode} mode, {s.method}, "
        f"dt = {s.dt:g} s",
    )  # fmt: skip
    out = staged.commit()

    held = "yes" if metrics["barrier_held"] else (
        f"no (|e| >= l = {float(ctl.l):g} first at t = {metrics['first_violation_time']:.4g} s)"
    )  # fmt: skip
    after = metrics["max_abs_e_after_1s"]
    after = f"{after:.6g} mN" if np.isfinite(after) else f"n/a (t_end = {s.t_end:g} s < 1 s)"
    print(f"simulated {s.t_end:g} s of {args.config} ({s.mode} mode, {s.method}, dt = {s.dt:g} s) "
          f"in {wall:.2f} s")  # fmt: skip
    print(f"  iae = {metrics['iae']:.6g} mN*s, max|e| after 1 s = {after}, barrier held: {held}")
    print(f"  wrote trajectory.csv, metrics.json, config.toml and {len(figures)} figure(s) "
          f"to {out}")  # fmt: skip
    return EXIT_OK


from piezojax.cli import sweep as cli_sweep  # noqa: E402,F401  (registers sweep, attack)

# isort: split
from piezojax.cli import identify as cli_identify  # noqa: E402,F401  (registers fit, predict)

# isort: split
from piezojax.cli import tune as cli_tune  # noqa: E402,F401  (registers tune)

# isort: split
from piezojax.cli import compare as cli_compare  # noqa: E402,F401  (registers compare)

# --------------------------------------------------------------------------------------------
# Entry point


def _run(args: argparse.Namespace) -> int:
    """Run the chosen subcommand and turn its expected failures into one line and an exit code;
    a staged output directory that was not committed is discarded."""
    try:
        with reported_warnings():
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
    use_small_loops()  # XLA:CPU's one-kernel loops, before the first computation (xla_flags)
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
