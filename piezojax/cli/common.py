"""What every subcommand shares: the registry (``@subcommand``, ``arg``), the shared arguments
(``CONFIG``, ``OUT``, ``FORCE``, ``NO_PROGRESS``), the exit codes, one-line errors and warnings,
loading a configuration (float64 enabled first when it asks) and the staged output directory."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import pathlib
import sys
import threading
import tomllib
import warnings
from collections.abc import Callable, Iterator
from typing import Any

import jax

from piezojax import __version__
from piezojax._xla import cache as compile_cache
from piezojax._xla.cache import CACHE_WARNING, ENV_DIR, ENV_DISABLE
from piezojax.cli.timing import Timings
from piezojax.config.common import ConfigError
from piezojax.config.simulation import Config, parse_config
from piezojax.io import OutputDir, closing, write_bytes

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
NO_PROGRESS = arg("--no-progress", action="store_true", help="no progress bar")
NO_FIGURES = arg("--no-figures", action="store_true",
                 help="write no PNG figures (the data files and the summary are the same)")  # fmt: skip
NO_COMPILE_CACHE = arg("--no-compile-cache", action="store_true",
                       help=f"do not use the persistent compilation cache (default: on, in "
                       f"$XDG_CACHE_HOME/piezojax or ~/.cache/piezojax; {ENV_DIR}=DIR moves it, "
                       f"{ENV_DISABLE}=1 turns it off like this flag)")  # fmt: skip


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
        key = text
        if CACHE_WARNING.search(text):  # JAX's, one per entry: one line for all of them
            key = "compilation cache"
            text = (f"the compilation cache failed ({text[:240]}); the run goes on, compiling "
                    "what it could not load (further cache messages are not shown; "
                    "--no-compile-cache turns the cache off)")  # fmt: skip
        if key not in seen:
            seen.add(key)
            warn(text)

    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = show
        yield


def timings(args: argparse.Namespace) -> Timings:
    """The command's ``Timings`` (made by ``start_compile_cache``; a new one where a caller ran
    a subcommand's function directly)."""
    t = getattr(args, "_timings", None)
    if t is None:
        t = args._timings = Timings()
    return t


def warm_up_figures(args: argparse.Namespace) -> None:
    """For a command that will draw (it has ``--no-figures`` and was not given it): import
    matplotlib and draw a throwaway figure in a daemon thread, while the main thread parses
    and compiles (much of which runs outside the GIL), so that the first real figure does not
    pay those fixed costs. Failures are left to the real figures to report."""
    if getattr(args, "no_figures", True):
        return

    from piezojax.plots import WARMING  # no matplotlib yet

    WARMING.acquire()  # before the thread starts: no real figure can begin before it is done

    def work() -> None:
        try:
            with contextlib.suppress(Exception):
                from piezojax.plots import render

                render.warm_up()
        finally:
            WARMING.release()

    try:
        threading.Thread(target=work, name=f"{PROG}-figures-warm-up", daemon=True).start()
    except RuntimeError:  # no thread to be had: draw without the warm-up
        WARMING.release()


def start_compile_cache(args: argparse.Namespace) -> None:
    """Before the command's first computation: start its ``Timings`` and turn the persistent
    compilation cache on (``piezojax._xla.cache``) unless ``--no-compile-cache`` or
    ``PIEZOJAX_NO_COMPILE_CACHE`` says not to; an unwritable directory warns once."""
    timings(args)
    if getattr(args, "no_compile_cache", False) or compile_cache.disabled_by_env():
        if compile_cache.cache_dir() is not None:  # an earlier command of this process set it
            compile_cache.disable_compile_cache()
    else:
        compile_cache.enable_compile_cache()


def _dtype_of(raw: dict) -> str:
    """``[simulation] dtype`` of a parsed file without validating it (default "float64")."""
    sim = raw.get("simulation", {})
    dtype = sim.get("dtype", "float64") if isinstance(sim, dict) else "float64"
    return dtype if isinstance(dtype, str) else "float64"


def config_folder(path: pathlib.Path) -> pathlib.Path:
    """The folder that a configuration's relative paths start from: the file's, or the current
    directory for one with no folder of its own (a pipe such as ``<(...)``)."""
    path = pathlib.Path(path)
    return path.resolve().parent if path.is_file() else pathlib.Path.cwd()


def load(path: pathlib.Path) -> tuple[Config, bytes]:
    """A configuration and its bytes, the file read once (so a pipe works too), float64
    enabled in JAX first when the file asks for it."""
    raw, source = read_raw(path)
    return parse_config(raw, config_folder(path)), source


def output_dir(args: argparse.Namespace, *inputs: pathlib.Path | None) -> OutputDir:
    """The staged output directory of ``args.out`` (``args.force``), checked and created before
    any work is done (``piezojax.io.OutputDir``): the run writes into it and commits it last."""
    return OutputDir(args.out, force=args.force, inputs=[p for p in inputs if p is not None],
                     note=f"command: {args.command}\npiezojax: {__version__}\n")  # fmt: skip


def read_raw(path: pathlib.Path) -> tuple[dict, bytes]:
    """The TOML mapping of a config file and its bytes (copied verbatim into the outputs), the
    file read once (a pipe such as ``<(...)`` works too), enabling float64 in JAX first when
    the file asks for it."""
    path = pathlib.Path(path)
    try:
        source = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    try:
        raw = tomllib.loads(source.decode())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path} is not valid TOML: {err}") from None
    if _dtype_of(raw) == "float64" and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    return raw, source


def copy_config(out: pathlib.Path, source: bytes) -> None:
    """``DIR/config.toml``: the input file, verbatim."""
    write_bytes(out / "config.toml", source)
