"""The canvas every figure module draws on: a pyplot-free ``Figure`` with a fixed layout, long
lines decimated to what the PNG can show, and atomic PNG writes.

A fixed layout (margins in inches, set once per figure shape by ``subplots_adjust``) replaces
matplotlib's constrained layout, which measures every tick label and title in an extra draw before
the one that renders; a figure that needs the measuring asks for ``layout="constrained"``.
Titles sit at a fixed height above their axes (``axes.titley``), which skips the per-draw search
for top-side tick labels that these figures never have. Decimation keeps, for every pixel column
of an axes, the first, smallest, largest and last sample in time order, so a long line draws the
same pixels from a few vertices per column: peaks, steps and barrier crossings stay where they
are.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import weakref

import matplotlib
import matplotlib.image
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.transforms import Bbox

from piezojax import io
from piezojax.plots import WARMING

#: Default figure size [in] and resolution [dpi].
FIGSIZE = (8.0, 4.5)
DPI = 130

#: A line is decimated when it has more than this many samples per pixel column of its axes.
SAMPLES_PER_COLUMN = 4

#: Fixed-layout margins that fit an axes title and a suptitle's line [in].
TITLE_IN = 0.32
SUPTITLE_IN = 0.28

#: zlib level of the PNGs, below Pillow's default 6: the same pixels, written faster, in slightly
#: larger files.
PNG_COMPRESS_LEVEL = 3


@dataclasses.dataclass(frozen=True)
class Margins:
    """Fixed-layout margins [in]: around the grid of axes (``left``, ``right``, ``bottom``,
    ``top``) and between its columns (``wspace``) and rows (``hspace``). The defaults fit a y
    label with tick labels of up to six characters at 10 pt on the left, tick labels and an x
    label below, and a one-line title above."""

    left: float = 0.84
    right: float = 0.15
    bottom: float = 0.5
    top: float = TITLE_IN
    wspace: float = 0.8
    hspace: float = 0.62

    def replace(self, **changes) -> Margins:
        return dataclasses.replace(self, **changes)


def fixed_layout(fig: Figure, margins: Margins, nrows: int, ncols: int) -> None:
    """Place the grid of ``fig``'s subplots with ``margins`` [in] (``fig.subplots_adjust``)."""
    w, h = fig.get_size_inches()
    grid_w = w - margins.left - margins.right
    grid_h = h - margins.bottom - margins.top
    ax_w = (grid_w - (ncols - 1) * margins.wspace) / ncols
    ax_h = (grid_h - (nrows - 1) * margins.hspace) / nrows
    if ax_w <= 0 or ax_h <= 0:
        raise ValueError(
            f"figure of {w:g} x {h:g} in leaves no room for {nrows} x {ncols} axes inside "
            f"margins {margins}: enlarge figsize or shrink the margins"
        )
    fig.subplots_adjust(
        left=margins.left / w, right=1.0 - margins.right / w,
        bottom=margins.bottom / h, top=1.0 - margins.top / h,
        wspace=margins.wspace / ax_w, hspace=margins.hspace / ax_h,
    )  # fmt: skip


#: The fixed layout of each live figure: its margins and grid shape.
_LAYOUTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def new_figure(
    nrows: int = 1,
    ncols: int = 1,
    *,
    figsize=None,
    sharex: bool = False,
    margins: Margins | None = None,
    layout: str = "fixed",
):
    """A pyplot-free ``Figure`` with an Agg canvas and its axes (squeezed like ``subplots``).

    ``layout="fixed"`` places the axes with ``margins`` (default: ``Margins()`` with the rows
    closer together when they share x, since only the bottom row then has tick labels);
    ``layout="constrained"`` keeps matplotlib's constrained layout for a figure whose labels
    cannot be sized in advance.
    """
    with WARMING:  # a warm-up still drawing in its thread holds the fonts: wait for it
        pass
    if layout not in ("fixed", "constrained"):
        raise ValueError(f"layout must be 'fixed' or 'constrained', got {layout!r}")
    if figsize is None:
        figsize = (FIGSIZE[0], FIGSIZE[1] if nrows == 1 else 2.6 * nrows + 0.6)
    fig = Figure(figsize=figsize, dpi=DPI, layout="constrained" if layout != "fixed" else None)
    FigureCanvasAgg(fig)
    with matplotlib.rc_context({"axes.titley": 1.0}):
        axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False)
    if layout == "fixed":
        if margins is None:
            margins = Margins(hspace=0.18 if sharex else Margins.hspace)
        fixed_layout(fig, margins, nrows, ncols)
        _LAYOUTS[fig] = (margins, nrows, ncols)
    for ax in axes.flat:
        ax.grid(True, alpha=0.3, lw=0.6)
    return fig, (axes[0, 0] if axes.size == 1 else axes.squeeze())


def decimate(
    x: np.ndarray, y: np.ndarray, n_bins: int, lo: float | None = None, hi: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Min/max decimation of the line ``(x, y)`` into ``n_bins`` equal bins of ``[lo, hi]``.

    Keeps, in each bin (and in the stretches left of ``lo`` and right of ``hi``), the first, the
    smallest, the largest and the last sample, and the first NaN (so that a gap stays a gap), in
    their original order. ``x`` must be non-decreasing; a line whose ``x`` is not, or that has
    at most ``SAMPLES_PER_COLUMN * n_bins`` samples, is returned as it is. ``lo``, ``hi``
    default to ``x[0]``, ``x[-1]``. Returns ``(x, y)`` as float arrays.
    """
    x = np.asarray(x, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float).reshape(-1)
    n = x.size
    if n_bins < 1 or n != y.size or n <= SAMPLES_PER_COLUMN * n_bins:
        return x, y
    if not np.all(np.diff(x) >= 0):  # also False where x has a NaN
        return x, y
    lo = float(x[0]) if lo is None else float(lo)
    hi = float(x[-1]) if hi is None else float(hi)
    if not hi > lo:
        return x, y
    b = np.floor((x - lo) * (n_bins / (hi - lo)))
    b = np.clip(b, -1, n_bins)  # one bin for each stretch outside [lo, hi]
    b[x == hi] = n_bins - 1  # the right edge belongs to the last bin
    starts = np.concatenate([[0], np.flatnonzero(np.diff(b)) + 1])
    counts = np.diff(np.append(starts, n))
    idx = np.arange(n)
    nan = np.isnan(y)
    y_lo = np.where(nan, np.inf, y)
    y_hi = np.where(nan, -np.inf, y)
    is_min = y_lo == np.repeat(np.minimum.reduceat(y_lo, starts), counts)
    is_max = y_hi == np.repeat(np.maximum.reduceat(y_hi, starts), counts)
    keep = np.concatenate([
        starts,
        starts + counts - 1,
        np.minimum.reduceat(np.where(is_min, idx, n), starts),
        np.minimum.reduceat(np.where(is_max, idx, n), starts),
        np.minimum.reduceat(np.where(nan, idx, n), starts),
    ])  # fmt: skip
    keep = np.unique(keep)
    keep = keep[keep < n]
    return x[keep], y[keep]


def _columns(ax) -> int:
    """The axes' width in pixels."""
    fig = ax.get_figure(root=True)
    return max(1, int(np.ceil(ax.get_position().width * fig.get_figwidth() * fig.dpi)))


def decimate_lines(fig: Figure) -> int:
    """Decimate, in place, every long plain line of ``fig`` drawn in data coordinates on a
    linear x axis (``decimate`` with one bin per pixel column of its axes, over the axes' x
    limits); lines with markers or steps are left as they are. Returns how many were
    decimated."""
    done = 0
    for ax in fig.axes:
        if ax.get_xscale() != "linear":
            continue
        lines = [
            ln for ln in ax.get_lines()
            if ln.get_transform() is ax.transData and ln.get_drawstyle() == "default"
            and ln.get_marker() in ("None", "", " ", None)
        ]  # fmt: skip
        if not lines:
            continue
        lo, hi = sorted(ax.get_xlim())  # the autoscaled limits, from the full data
        n_bins = _columns(ax)
        for ln in lines:
            x, y = ln.get_data(orig=True)
            if np.size(x) <= SAMPLES_PER_COLUMN * n_bins:
                continue
            xd, yd = decimate(x, y, n_bins, lo, hi)
            if xd.size < np.size(x):
                ln.set_data(xd, yd)
                done += 1
    return done


def _decorations(ax, renderer):
    """The box of ``ax`` with its axis labels and title as drawn. Matplotlib places the labels
    outside the tick labels, so this bounds the tick labels too, from a few cached text
    extents instead of every tick's."""
    boxes = [ax.get_window_extent(renderer)]
    for text in (ax.xaxis.label, ax.yaxis.label, ax.title):
        if text.get_visible() and text.get_text():
            boxes.append(text.get_window_extent(renderer))
    return Bbox.union(boxes)


def _grown_margins(fig: Figure, margins: Margins, nrows: int, ncols: int) -> Margins | None:
    """Margins [in] that hold every axes' labels and title (``_decorations``; colorbars too) as
    drawn, or ``None`` if ``margins`` already do. Margins only grow, so a figure whose labels fit
    keeps its layout."""
    renderer = fig.canvas.get_renderer()
    px = 1.0 / fig.dpi
    need = dict(left={}, right={}, bottom={}, top={})  # by grid column / row, in inches
    for ax in fig.axes:
        if not ax.get_visible() or ax.get_subplotspec() is None:
            continue
        spec = ax.get_subplotspec().get_topmost_subplotspec()
        cell = spec.get_position(fig)  # the grid cell in figure fractions
        tight = _decorations(ax, renderer)
        w, h = fig.bbox.width, fig.bbox.height
        sides = dict(
            left=(cell.x0 * w - tight.x0) * px, right=(tight.x1 - cell.x1 * w) * px,
            bottom=(cell.y0 * h - tight.y0) * px, top=(tight.y1 - cell.y1 * h) * px,
        )  # fmt: skip
        keys = dict(left=spec.colspan.start, right=spec.colspan.stop - 1,
                    bottom=spec.rowspan.stop - 1, top=spec.rowspan.start)  # fmt: skip
        for side, size in sides.items():
            k = keys[side]
            need[side][k] = max(need[side].get(k, 0.0), size)
    if fig._suptitle is not None and fig._suptitle.get_text():
        sb = fig._suptitle.get_window_extent(renderer)
        need["top"][0] = need["top"].get(0, 0.0) + max(0.0, sb.height * px + 0.05)
    pad = 0.04  # inches between a label and the figure's edge or the next axes
    grown = dict(
        left=need["left"].get(0, 0.0) + pad,
        right=need["right"].get(ncols - 1, 0.0) + pad,
        bottom=need["bottom"].get(nrows - 1, 0.0) + pad,
        top=need["top"].get(0, 0.0) + pad,
        wspace=max((need["right"].get(c, 0.0) + need["left"].get(c + 1, 0.0) + pad
                    for c in range(ncols - 1)), default=0.0),
        hspace=max((need["bottom"].get(r, 0.0) + need["top"].get(r + 1, 0.0) + pad
                    for r in range(nrows - 1)), default=0.0),
    )  # fmt: skip
    changes = {k: v for k, v in grown.items() if v > getattr(margins, k)}
    return margins.replace(**changes) if changes else None


def save_figure(fig: Figure, path: str | os.PathLike) -> pathlib.Path:
    """Save ``fig`` as PNG at ``path`` atomically (its long lines decimated first,
    ``decimate_lines``) and return the path. A fixed-layout figure is drawn once; only if a
    label then sticks out of its margins are they widened and the figure drawn again."""
    path = pathlib.Path(path)
    decimate_lines(fig)
    layout = _LAYOUTS.get(fig)
    if layout is None or fig.get_layout_engine() is not None:
        with io.atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=DPI,
                        pil_kwargs=dict(compress_level=PNG_COMPRESS_LEVEL))  # fmt: skip
        return path
    canvas = fig.canvas
    canvas.draw()
    margins, nrows, ncols = layout
    grown = _grown_margins(fig, margins, nrows, ncols)
    if grown is not None:
        fixed_layout(fig, grown, nrows, ncols)
        _LAYOUTS[fig] = (grown, nrows, ncols)
        canvas.draw()
    with io.atomic_path(path) as tmp:
        matplotlib.image.imsave(
            tmp, np.asarray(canvas.buffer_rgba()), format="png", origin="upper", dpi=DPI,
            metadata={"Software": f"Matplotlib version{matplotlib.__version__}, "
                      "https://matplotlib.org/"},
            pil_kwargs=dict(compress_level=PNG_COMPRESS_LEVEL),
        )  # fmt: skip
    return path


def warm_up() -> None:
    """Draw a throwaway figure into memory: loads the fonts and builds matplotlib's mathtext
    parser, the fixed costs of a process's first figure (the CLI does this in a background
    thread while it parses and compiles, holding ``piezojax.plots.WARMING``:
    ``piezojax.cli.common.warm_up_figures``)."""
    import io as _io

    fig = Figure(figsize=FIGSIZE, dpi=DPI)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    ax.plot([0.0, 1.0], [0.0, 1.0], label=r"$\hat f$")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(r"$f - f^d$ [mN]")
    ax.set_title("warm-up")
    ax.legend(loc="upper left")
    fig.savefig(_io.BytesIO(), format="png", dpi=DPI)
