"""Files: atomic writes, output directories that are never silently overwritten, CSV and JSON.

Every file is written to a temporary name in its target directory and renamed into place
(``os.replace`` is atomic on POSIX), so a crash never leaves a half-written result.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import pathlib
import shutil
import tempfile
from collections.abc import Iterator, Mapping, Sequence

import numpy as np

_UMASK = os.umask(0)
os.umask(_UMASK)


class OutputExistsError(FileExistsError):
    """The output directory exists and ``force`` was not given."""


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[pathlib.Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` if the block succeeds."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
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


def prepare_output_dir(path: str | os.PathLike, force: bool = False) -> pathlib.Path:
    """Create ``path``; refuse if it exists and is not empty, unless ``force`` (then empty it)."""
    path = pathlib.Path(path)
    if path.exists():
        if not path.is_dir():
            raise OutputExistsError(f"output path {path} exists and is not a directory")
        if any(path.iterdir()):
            if not force:
                raise OutputExistsError(
                    f"output directory {path} already exists; pass --force to overwrite it"
                )
            shutil.rmtree(path)
    path.mkdir(parents=True, exist_ok=True)
    return path
