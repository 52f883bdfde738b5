"""Files: atomic writes, output directories that are never silently overwritten, CSV and JSON.

Every file is written to a temporary name in its target directory and renamed into place
(``os.replace`` is atomic on POSIX), so a crash never leaves a half-written result.

A command's output directory is staged (:class:`OutputDir`): its files are written into a hidden
sibling directory, which is renamed onto ``--out`` once everything is written. An interrupted or
failed run therefore leaves no ``--out`` at all, and a directory piezojax wrote carries a marker
file (``.piezojax-output``), the only kind of directory that ``--force`` replaces.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import pathlib
import shutil
import tempfile
import threading
from collections.abc import Iterable, Iterator, Mapping, Sequence

import numpy as np

_UMASK = os.umask(0)
os.umask(_UMASK)

#: The file that marks a directory as written by piezojax (``--force`` replaces only those).
MARKER = ".piezojax-output"

#: What the marker file says (followed by the command and version, where known).
MARKER_TEXT = "This directory was written by piezojax; `--force` may replace it.\n"

#: Suffix of the hidden staging directories (``.NAME.XXXX.partial``) beside an output directory.
STAGING_SUFFIX = ".partial"


class OutputExistsError(FileExistsError):
    """The output directory exists and ``force`` was not given, or may not be replaced."""


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[pathlib.Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` if the block succeeds."""
    path = pathlib.Path(path)
    with _LOCK:  # not while discard_all removes a staging directory (ensure_dir)
        ensure_dir(path.parent)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp = pathlib.Path(tmp)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text(path: str | os.PathLike, text: str) -> pathlib.Path:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return pathlib.Path(path)


def write_bytes(path: str | os.PathLike, data: bytes) -> pathlib.Path:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return pathlib.Path(path)


def _jsonable(x):
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if hasattr(x, "shape") or isinstance(x, (np.generic,)):
        a = np.asarray(x)
        if a.ndim:
            return [_jsonable(v) for v in a.tolist()]
        x = a.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    return x


def write_json(path: str | os.PathLike, data) -> pathlib.Path:
    """Write ``data`` (arrays and NumPy scalars allowed; inf as "inf", NaN as null) as JSON."""
    return write_text(path, json.dumps(_jsonable(data), indent=2) + "\n")


def write_csv(
    path: str | os.PathLike, columns: Mapping[str, Sequence[float]], precision: int = 10
) -> pathlib.Path:
    """Write equal-length columns as CSV with a header line, atomically."""
    names = list(columns)
    data = np.column_stack([np.asarray(columns[n], dtype=float) for n in names])
    with atomic_path(path) as tmp:
        np.savetxt(tmp, data, delimiter=",", header=",".join(names), comments="",
                   fmt=f"%.{precision}g")  # fmt: skip
    return pathlib.Path(path)


# --------------------------------------------------------------------------------------------
# Output directories


def _resolved(path: str | os.PathLike) -> pathlib.Path:
    return pathlib.Path(os.path.abspath(os.path.expanduser(path))).resolve()


def check_output_target(
    path: str | os.PathLike, force: bool = False, inputs: Iterable[str | os.PathLike] = ()
) -> pathlib.Path:
    """Refuse an output directory that must not be written or replaced; touch nothing.

    Refused always: an empty path, the current directory or one of its parents, the home
    directory, a filesystem root, a directory that holds one of ``inputs`` (the run's config,
    data or fit files), and a path that exists and is not a directory. Refused unless ``force``:
    a non-empty directory. Refused even with ``force``: a non-empty directory without the
    :data:`MARKER` file, i.e. one that piezojax did not write. Returns the resolved path.
    """
    if str(path).strip() == "":
        raise OutputExistsError("the output directory is empty (''): give --out DIR")
    target = _resolved(path)
    cwd = pathlib.Path.cwd().resolve()
    home = pathlib.Path.home().resolve()
    if target == home or target.parent == target:
        what = "the home directory" if target == home else "a filesystem root"
        raise OutputExistsError(f"output directory {path} is {what}; give a new directory")
    if target == cwd or cwd.is_relative_to(target):
        what = "the current directory" if target == cwd else "a parent of the current directory"
        raise OutputExistsError(
            f"output directory {path} is {what}; give a new directory, e.g. --out results/run1"
        )
    for item in inputs:
        if item is None:
            continue
        src = _resolved(item)
        if src == target or src.is_relative_to(target):
            raise OutputExistsError(
                f"output directory {path} holds an input of this run ({item}); "
                "give a directory that holds none of the inputs"
            )
    if target.exists() or target.is_symlink():
        if not target.is_dir():
            raise OutputExistsError(f"output path {path} exists and is not a directory")
        if any(target.iterdir()):
            if not force:
                raise OutputExistsError(
                    f"output directory {path} already exists; pass --force to replace it"
                )
            if not (target / MARKER).is_file():
                raise OutputExistsError(
                    f"output directory {path} was not written by piezojax (no {MARKER} file), "
                    "so --force will not replace it; choose another --out or remove it yourself"
                )
    return target


_LOCK = threading.RLock()
_OPEN: set[OutputDir] = set()
_CLOSING = threading.Event()
_DISCARDED: list[pathlib.Path] = []


class OutputDir:
    """A command's output directory, written atomically.

    ``OutputDir(path, force, inputs)`` checks ``path`` (:func:`check_output_target`) and makes
    the hidden staging directory beside it at once, so an unwritable location fails before any
    work. Files are written into :attr:`path` (the staging directory); :meth:`commit` renames it
    onto the target (replacing a previous piezojax output when ``force``); :meth:`discard`
    deletes it. A staged directory that is neither committed nor discarded is deleted by
    :func:`discard_all` (the CLI calls it on errors and on Ctrl-C).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        force: bool = False,
        inputs: Iterable[str | os.PathLike] = (),
        *,
        note: str = "",
    ) -> None:
        self.requested = pathlib.Path(path)
        self.target = check_output_target(path, force, inputs)
        self.force = force
        parent = self.target.parent
        # made and registered under the lock that discard_all holds, so that a Ctrl-C can never
        # fall between the mkdtemp and the registration and leave an unregistered staging dir
        with _LOCK:
            if _CLOSING.is_set():
                raise KeyboardInterrupt
            try:
                parent.mkdir(parents=True, exist_ok=True)
                staging = tempfile.mkdtemp(
                    prefix=f".{self.target.name}.", suffix=STAGING_SUFFIX, dir=parent
                )
            except OSError as err:
                raise OutputExistsError(
                    f"cannot write the output directory {path} ({err.strerror or err} in "
                    f"{parent}); choose a writable --out"
                ) from None
            self.path = pathlib.Path(staging)
            _OPEN.add(self)
        os.chmod(self.path, 0o777 & ~_UMASK)  # mkdtemp makes 0700; give the usual permissions
        (self.path / MARKER).write_text(MARKER_TEXT + note)

    def __truediv__(self, name: str) -> pathlib.Path:
        return self.path / name

    def commit(self) -> pathlib.Path:
        """Rename the staging directory onto the target (the previous piezojax output, if any
        and ``force``, is removed after the rename); return the target as the user gave it."""
        with _LOCK:
            if self not in _OPEN:
                raise RuntimeError("output directory already committed or discarded")
            t = self.target
            old = None
            if t.exists():
                # checked again: the directory may have changed while the run worked
                check_output_target(self.requested, self.force)
                if any(t.iterdir()):
                    old = pathlib.Path(tempfile.mkdtemp(prefix=f".{t.name}.", suffix=".old",
                                                        dir=t.parent))  # fmt: skip
                    os.rename(t, old / "d")
                else:
                    t.rmdir()
            try:
                os.rename(self.path, t)
            except OSError:
                if old is not None:
                    os.rename(old / "d", t)
                    shutil.rmtree(old, ignore_errors=True)
                raise
            _OPEN.discard(self)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return self.requested

    def discard(self) -> None:
        """Delete the staging directory (nothing is written to the target).

        It is renamed away first, so that a writer still running (the interrupted worker
        thread) finds no directory to write into, and then deleted."""
        with _LOCK:
            if self not in _OPEN:
                return
            _OPEN.discard(self)
            _DISCARDED.append(self.path)
            trash = self.path.with_name(self.path.name + ".discarded")
            try:
                os.rename(self.path, trash)
            except OSError:
                trash = self.path
            shutil.rmtree(trash, ignore_errors=True)


def remove_recreated() -> None:
    """Delete a discarded staging directory that a writer still running made again (its
    ``mkdtemp`` name is this process's own, so nothing else can be there)."""
    with _LOCK:
        for path in _DISCARDED:
            if path.exists():
                shutil.rmtree(path, ignore_errors=True)


def ensure_dir(path: str | os.PathLike) -> pathlib.Path:
    """``mkdir -p path``, unless the process is ending after an interrupt: then
    ``KeyboardInterrupt``, so that a writer still running cannot make a discarded staging
    directory again. The check and the ``mkdir`` hold the lock that ``discard_all`` holds."""
    path = pathlib.Path(path)
    with _LOCK:
        if _CLOSING.is_set():
            raise KeyboardInterrupt
        path.mkdir(parents=True, exist_ok=True)
    return path


def closing() -> bool:
    """Whether the process is ending after an interrupt (``discard_all(closing=True)``)."""
    return _CLOSING.is_set()


def discard_all(*, closing: bool = False) -> None:
    """Discard every staged output directory not yet committed (errors, Ctrl-C). With
    ``closing`` (the process is about to end), :func:`atomic_path` writes nothing more."""
    with _LOCK:
        if closing:
            _CLOSING.set()
        for o in list(_OPEN):
            o.discard()


def prepare_output_dir(
    path: str | os.PathLike, force: bool = False, inputs: Iterable[str | os.PathLike] = ()
) -> pathlib.Path:
    """Create ``path`` and mark it as piezojax's, for scripts that write straight into it.

    The checks are :func:`check_output_target`'s; with ``force`` a previous piezojax output is
    emptied first. (The CLI uses :class:`OutputDir`, which also makes the write atomic.)
    """
    target = check_output_target(path, force, inputs)
    path = pathlib.Path(path)
    if target.exists() and any(target.iterdir()):
        shutil.rmtree(target)
    path.mkdir(parents=True, exist_ok=True)
    (path / MARKER).write_text(MARKER_TEXT)
    return path
