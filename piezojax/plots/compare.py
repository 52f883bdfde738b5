"""The figure of a model comparison (``piezojax.identify.compare``): measured and fitted loops side
by side on the held-out window, one panel per model, and a panel of the held-out residuals of every
model. Pyplot-free, saved atomically (``plots.simulation``)."""

from __future__ import annotations

import math
import os
import pathlib
from typing import Any

import numpy as np

from piezojax.plots.render import Margins, new_figure, save_figure

_COLORS = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2",
           "#17becf", "#bcbd22", "#7f7f7f")  # fmt: skip


def plot_comparison(
    result: dict[str, Any], out: str | os.PathLike, smooth_s: float = 0.05
) -> list[pathlib.Path]:
    """Write ``loops.png``: displacement against voltage on the held-out window, measured
    (black) and model (colour), one panel per model, and a last panel with every model's
    held-out residual (model - measured) against time, averaged over ``smooth_s`` [s]."""
    out = pathlib.Path(out)
    rows = result["rows"]
    n = len(rows) + 1
    ncols = min(4, n)
    nrows = math.ceil(n / ncols)
    # Small type (8 pt labels, 7 pt ticks) and a two-line title on the residual panel.
    margins = Margins(left=0.62, right=0.12, bottom=0.45, top=0.45, wspace=0.7, hspace=0.8)
    fig, axes = new_figure(nrows, ncols, figsize=(3.3 * ncols, 3.0 * nrows + 0.4),
                           margins=margins)  # fmt: skip
    axes = np.atleast_1d(axes).ravel()
    t0, t1 = result["test_window"]
    for i, r in enumerate(rows):
        ax = axes[i]
        pr = r["prediction"]
        sel = np.asarray(pr["test"], bool)
        u, y, ym = (np.asarray(pr[k], dtype=float)[sel] for k in ("u", "y", "y_model"))
        ax.plot(u, y, color="#222222", lw=0.6, label="measured")
        ax.plot(u, ym, color=_COLORS[i % len(_COLORS)], lw=0.8, ls="--", label="model")
        ax.set_title(f"{r['label']}: {r['nrmse_test']:.2%} held out", fontsize=9)
        ax.set_xlabel("voltage [V]", fontsize=8)
        ax.set_ylabel("displacement [µm]", fontsize=8)
        ax.tick_params(labelsize=7)
        if i == 0:
            ax.legend(loc="upper left", fontsize=7)
    ax = axes[len(rows)]
    for i, r in enumerate(rows):
        pr = r["prediction"]
        sel = np.asarray(pr["test"], bool)
        t = np.asarray(pr["t"], dtype=float)[sel]
        e = (np.asarray(pr["y_model"], dtype=float) - np.asarray(pr["y"], dtype=float))[sel]
        w = max(1, int(round(smooth_s / float(np.median(np.diff(t)))))) if t.size > 1 else 1
        if e.size > w:
            e = np.convolve(e, np.ones(w) / w, mode="valid")
            t = t[(w - 1) // 2 : (w - 1) // 2 + e.size]
        ax.plot(t, e, color=_COLORS[i % len(_COLORS)], lw=0.9, label=r["label"])
    ax.set_title(f"held-out residual, {t0:g} ≤ t < {t1:g} s\n{smooth_s * 1e3:g} ms average "
                 "(noise removed)", fontsize=8)  # fmt: skip
    ax.set_xlabel("time [s]", fontsize=8)
    ax.set_ylabel("model - measured [µm]", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.legend(loc="lower left", fontsize=6, ncol=2, framealpha=0.6)
    for ax in axes[len(rows) + 1 :]:
        ax.set_visible(False)
    return [save_figure(fig, out / "loops.png")]


__all__ = ["plot_comparison"]
