"""Figures of a fit: measured and simulated output over time, the residual, and the loop
(output against input) measured and simulated. Pyplot-free, saved atomically
(``plots.simulation``)."""

from __future__ import annotations

import os
import pathlib

import numpy as np

from piezojax.plots.simulation import new_figure, save_figure


def plot_fit(
    t: np.ndarray,
    u: np.ndarray,
    y: np.ndarray,
    y_sim: np.ndarray,
    out: str | os.PathLike,
    *,
    input_label: str,
    output_label: str,
    title: str = "",
    mask: np.ndarray | None = None,
) -> list[pathlib.Path]:
    """Write ``output.png``, ``residual.png`` and ``loop.png`` into ``out``; ``mask`` marks the
    samples in the loss (the rest, e.g. a warm-up, is drawn but shaded)."""
    out = pathlib.Path(out)
    t, u, y, y_sim = (np.asarray(a, dtype=float) for a in (t, u, y, y_sim))
    head = (title + ": ") if title else ""
    paths = []

    fig, ax = new_figure()
    ax.plot(t, y, color="#222222", lw=0.8, label="measured")
    ax.plot(t, y_sim, color="#d62728", lw=0.8, ls="--", label="model (free run)")
    if mask is not None and not np.all(mask):
        ax.fill_between(t, 0, 1, where=~np.asarray(mask, bool), color="0.85",
                        transform=ax.get_xaxis_transform(), label="not in the loss")  # fmt: skip
    ax.set_xlabel("time [s]")
    ax.set_ylabel(output_label)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(head + "measured and simulated output")
    paths.append(save_figure(fig, out / "output.png"))

    fig, ax = new_figure()
    ax.plot(t, y_sim - y, color="#1f77b4", lw=0.6)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("model - measured, " + output_label)
    ax.set_title(head + "residual")
    paths.append(save_figure(fig, out / "residual.png"))

    fig, ax = new_figure(figsize=(6.5, 5.0))
    ax.plot(u, y, color="#222222", lw=0.7, label="measured")
    ax.plot(u, y_sim, color="#d62728", lw=0.7, ls="--", label="model")
    ax.set_xlabel(input_label)
    ax.set_ylabel(output_label)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(head + "hysteresis loop, measured and model")
    paths.append(save_figure(fig, out / "loop.png"))
    return paths
