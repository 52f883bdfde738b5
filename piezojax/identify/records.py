r"""The input/output records that identification fits (:class:`Record`), and reading them from
CSV files, validated (SPEC §7).

A measured record is a time column, an input column and (for fitting) an output column, named in the
file's header line (UTF-8, with or without a byte-order mark, any line ends). Rejected, with the
file named: a file that is not UTF-8 CSV text, and two columns of the same name; with the file
line and column named: a missing column, a value that is not a finite number, a time base that
does not increase, a step that departs from the median step by more than ``MAX_JITTER``
(relative; measured files jitter, the piezo file by ±1.5e-4), fewer than ``MIN_SAMPLES``
samples, a unit not convertible to the model's, and a column whose name carries a unit suffix
(``force_mN``) that contradicts the unit the configuration declares.
Values are converted to the model's units; the record is then treated as uniformly sampled with
the median step.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import pathlib

import numpy as np

from piezojax.identify.model import FitError

inf = math.inf


@dataclasses.dataclass(frozen=True)
class Record:
    """One input/output record on a uniform time base: ``t`` [s], input ``u``, output ``y``
    (``None`` for prediction only); 1-D NumPy arrays of equal length."""

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray | None = None
    name: str = "record"

    @property
    def dt(self) -> float:
        return float(np.median(np.diff(self.t)))

    def window(self, t_start: float = -inf, t_end: float = inf) -> Record:
        """The samples with ``t_start <= t < t_end``."""
        keep = (self.t >= t_start) & (self.t < t_end)
        y = None if self.y is None else self.y[keep]
        return Record(self.t[keep], self.u[keep], y, self.name)


#: Largest accepted relative departure of a time step from the median step (SPEC §7).
MAX_JITTER = 1e-3
#: Fewest samples a record may have.
MIN_SAMPLES = 16

#: Units by dimension, as factors to the first (SI-like) unit of each dimension.
UNITS: dict[str, dict[str, float]] = {
    "time": {"s": 1.0, "ms": 1e-3, "us": 1e-6},
    "length": {"m": 1.0, "mm": 1e-3, "um": 1e-6, "nm": 1e-9},
    "force": {"N": 1.0, "mN": 1e-3, "uN": 1e-6},
    "voltage": {"V": 1.0, "mV": 1e-3, "kV": 1e3},
}
_DIMENSION = {u: d for d, us in UNITS.items() for u in us}


def unit_factor(from_unit: str, to_unit: str, what: str = "value") -> float:
    """The factor that converts a value in ``from_unit`` to ``to_unit`` (same dimension)."""
    for u in (from_unit, to_unit):
        if u not in _DIMENSION:
            raise FitError(f"{what}: unknown unit {u!r}; known units: {', '.join(_DIMENSION)}")
    if _DIMENSION[from_unit] != _DIMENSION[to_unit]:
        raise FitError(f"{what}: unit {from_unit!r} ({_DIMENSION[from_unit]}) cannot be "
                       f"converted to {to_unit!r} ({_DIMENSION[to_unit]})")  # fmt: skip
    d = UNITS[_DIMENSION[from_unit]]
    return d[from_unit] / d[to_unit]


def _check_suffix(column: str, unit: str, key: str) -> None:
    """A column named ``<quantity>_<unit>`` must carry the unit the configuration declares."""
    head, _, suffix = column.rpartition("_")
    if head and suffix in _DIMENSION and suffix != unit:
        raise FitError(f"column '{column}' carries unit {suffix!r} but the configuration "
                       f"declares {key} = {unit!r}")  # fmt: skip


def _read_csv(path: pathlib.Path, header_only: bool = False) -> tuple[list[str], list[list[str]]]:
    """The header (names stripped) and the rows of a CSV file.

    UTF-8, with or without the byte-order mark a spreadsheet writes (``utf-8-sig``), and any
    line ends (LF, CRLF, CR). Comma-separated, or as a spreadsheet in a decimal-comma locale
    saves it: separated by semicolons (or tabs) with a decimal comma, which is read as a point.
    Raises :class:`FitError` naming the file when it is empty, is not UTF-8 text (a binary or
    Latin-1 file) or not CSV, and when two columns share a name (which one would be read is
    ambiguous; empty names, as trailing commas make, are not compared).
    """
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            first = fh.readline()
            fh.seek(0)
            # the header decides: a line with no comma but semicolons (or tabs) is that locale's
            delimiter = next((d for d in ";\t" if "," not in first and d in first), ",")
            reader = csv.reader(fh, delimiter=delimiter)
            try:
                header = [h.strip() for h in next(reader)]
            except StopIteration:
                raise FitError(f"{path}: empty file (a header line and data rows are "
                               "needed)") from None  # fmt: skip
            rows = [] if header_only else list(reader)
            if delimiter != ",":  # its decimal separator is a comma
                rows = [[c.replace(",", ".") for c in row] for row in rows]
    except UnicodeDecodeError as err:
        raise FitError(f"{path}: not a UTF-8 text file (byte 0x{err.object[err.start]:02x} at "
                       f"offset {err.start} cannot be decoded); give a CSV file saved as "
                       "UTF-8 text") from None  # fmt: skip
    except csv.Error as err:
        raise FitError(f"{path}: not a readable CSV file ({err}); give a CSV file saved as "
                       "UTF-8 text") from None  # fmt: skip
    seen: dict[str, int] = {}
    for j, name in enumerate(header):
        if name and name in seen:
            raise FitError(f"{path}: column name '{name}' appears twice in the header (columns "
                           f"{seen[name] + 1} and {j + 1}); give every column its own name")  # fmt: skip
        seen[name] = j
    return header, rows


def read_columns(path: str | os.PathLike, columns: dict[str, str | None]) -> dict[str, np.ndarray]:
    """Read the named columns of a CSV file with a header line.

    ``columns`` maps a role (``time``, ``input``, ``output``) to a column name, or to ``None``
    for an optional column; an optional column missing from the file is left out of the result.
    Raises :class:`FitError` naming the file line of the first value that is not a finite number.
    """
    path = pathlib.Path(path)
    header, rows = _read_csv(path)
    index = {}
    for role, name in columns.items():
        if name is None:
            continue
        if name not in header:
            raise FitError(f"{path}: no column '{name}' (the {role} column); the file has "
                           f"{', '.join(header)}")  # fmt: skip
        index[role] = header.index(name)
    out = {role: np.empty(len(rows)) for role in index}
    for i, row in enumerate(rows):
        line = i + 2
        for role, j in index.items():
            try:
                v = float(row[j])
            except (IndexError, ValueError):
                got = row[j] if j < len(row) else "nothing"
                raise FitError(f"{path} line {line}, column '{header[j]}': {got!r} is not a "
                               "number") from None  # fmt: skip
            if not math.isfinite(v):
                raise FitError(f"{path} line {line}, column '{header[j]}': {row[j].strip()} is "
                               "not a finite number")  # fmt: skip
            out[role][i] = v
    return out


def check_time_base(t: np.ndarray, where: str = "record") -> float:
    """Raise unless ``t`` increases with steps within ``MAX_JITTER`` of the median; return the
    median step. Lines are those of a CSV file with one header line."""
    if t.size < MIN_SAMPLES:
        raise FitError(f"{where}: {t.size} samples, at least {MIN_SAMPLES} are needed")
    dt = np.diff(t)
    bad = np.nonzero(dt <= 0)[0]
    if bad.size:
        i = int(bad[0]) + 1
        raise FitError(f"{where} line {i + 2}: time {t[i]:.9g} s does not increase (previous "
                       f"{t[i - 1]:.9g} s)")  # fmt: skip
    med = float(np.median(dt))
    jitter = np.abs(dt / med - 1.0)
    bad = np.nonzero(jitter > MAX_JITTER)[0]
    if bad.size:
        i = int(bad[0]) + 1
        raise FitError(f"{where} line {i + 2}: non-uniform time base, step {dt[i - 1]:.6g} s "
                       f"departs from the median step {med:.6g} s by {jitter[i - 1]:.2e} "
                       f"(relative), more than {MAX_JITTER:g}")  # fmt: skip
    return med


def load_record(
    path: str | os.PathLike,
    *,
    time: str,
    input: str,
    output: str | None,
    units: dict[str, str],
    model_units: dict[str, str],
    output_required: bool = True,
    t_start: float = -math.inf,
    t_end: float = math.inf,
) -> Record:
    """Load and validate one record (module docstring); convert to ``model_units``.

    ``units`` and ``model_units`` map ``time``, ``input``, ``output`` to unit names (the
    configuration's and the model's). ``output_required=False`` accepts a file without the
    output column (prediction). The window ``t_start <= t < t_end`` is applied after the checks.
    """
    path = pathlib.Path(path)
    names = dict(time=time, input=input, output=output)
    for role in ("time", "input", "output"):
        _check_suffix(names[role], units[role], f"{role}_unit")
    factors = {r: unit_factor(units[r], model_units[r], f"{r}_unit") for r in names}
    if output_required:
        cols = read_columns(path, names)
    else:
        header, _ = _read_csv(path, header_only=True)
        cols = read_columns(path, dict(names, output=output if output in header else None))
    t = cols["time"] * factors["time"]
    check_time_base(t, str(path))
    y = cols["output"] * factors["output"] if "output" in cols else None
    rec = Record(t, cols["input"] * factors["input"], y, name=path.name).window(t_start, t_end)
    if rec.t.size < MIN_SAMPLES:
        raise FitError(f"{path}: {rec.t.size} samples in the window [{t_start}, {t_end}) s, at "
                       f"least {MIN_SAMPLES} are needed")  # fmt: skip
    return rec


__all__ = ["MAX_JITTER", "MIN_SAMPLES", "UNITS", "Record", "check_time_base", "load_record",
           "read_columns", "unit_factor"]  # fmt: skip
