"""Figures of sweeps and attacks: probability maps, histograms, worst trajectories, the worst
disturbance found. Pyplot-free (``plots.new_figure``), saved atomically (``plots.save_figure``).
Units: force mN, time s, disturbance mN/s."""

from __future__ import annotations

import os
import pathlib
from collections.abc import Mapping, Sequence

import numpy as np

from piezojax.plots.simulation import COLORS, new_figure, save_figure


def plot_probability_map(
    p: np.ndarray, axes: Sequence[tuple[str, Sequence[float]]], path: str | os.PathLike,
    title: str = "",
) -> pathlib.Path:  # fmt: skip
    """P(|e| < l held) over a 2-D grid as a heat map with the values written in (a line over a
    1-D grid, a bar for none)."""
    fig, ax = new_figure()
    if len(axes) == 2:
        (n0, v0), (n1, v1) = axes
        im = ax.imshow(p, origin="lower", aspect="auto", vmin=0.0, vmax=1.0, cmap="viridis")
        ax.set_xticks(range(len(v1)), [f"{v:.3g}" for v in v1], fontsize=7)
        ax.set_yticks(range(len(v0)), [f"{v:.3g}" for v in v0], fontsize=7)
        if p.size <= 400:
            for i in range(p.shape[0]):
                for j in range(p.shape[1]):
                    ax.text(j, i, f"{p[i, j]:.2f}", ha="center", va="center", fontsize=6,
                            color="w" if p[i, j] < 0.6 else "k")  # fmt: skip
        ax.set_xlabel(n1)
        ax.set_ylabel(n0)
        ax.grid(False)
        fig.colorbar(im, ax=ax, label="P(|e| < l held)")
    elif len(axes) == 1:
        (n0, v0) = axes[0]
        ax.plot(v0, p, "o-", color=COLORS["f"])
        ax.set_xlabel(n0)
        ax.set_ylabel("P(|e| < l held)")
        ax.set_ylim(-0.02, 1.02)
    else:
        ax.bar([0], [float(np.ravel(p)[0])], color=COLORS["f"])
        ax.set_ylabel("P(|e| < l held)")
        ax.set_ylim(0, 1.02)
    ax.set_title(title or "probability that the barrier |e| < l held", fontsize=9)
    return save_figure(fig, path)


def plot_histograms(cols: Mapping[str, np.ndarray], l: float, path: str | os.PathLike,
                    title: str = "") -> pathlib.Path:  # fmt: skip
    """Histograms of max|e| (with the barrier l marked) and of iae over all scenarios."""
    fig, axs = new_figure(1, 2, figsize=(9.0, 3.6))
    for ax, name, unit in ((axs[0], "max_abs_e", "mN"), (axs[1], "iae", "mN·s")):
        x = np.asarray(cols[name], float)
        x = x[np.isfinite(x)]
        if x.size:
            ax.hist(x, bins=min(60, max(10, int(np.sqrt(x.size)))), color=COLORS["f"], alpha=0.8)
        if name == "max_abs_e":
            ax.axvline(l, color=COLORS["bound"], ls="--", label=f"l = {l:g}")
            ax.legend(fontsize=8)
        ax.set_xlabel(f"{name} [{unit}]")
        ax.set_ylabel("scenarios")
    fig.suptitle(title or f"{np.asarray(cols['index']).size} scenarios", fontsize=9)
    return save_figure(fig, path)


def plot_worst_trajectories(trajs: Sequence[tuple[str, Mapping[str, np.ndarray]]], l: float,
                            path: str | os.PathLike) -> pathlib.Path:  # fmt: skip
    """e(t) (top) and δ(t) (bottom) of a few worst scenarios, the barrier ±l dashed."""
    fig, axs = new_figure(2, 1, sharex=True)
    for label, s in trajs:
        axs[0].plot(s["t"], s["e"], lw=0.8, label=label)
        axs[1].plot(s["t"], s["delta"], lw=0.8)
    for y in (l, -l):
        axs[0].axhline(y, color=COLORS["bound"], ls="--", lw=1.0)
    axs[0].set_ylabel("e [mN]")
    axs[0].legend(fontsize=7, loc="best")
    axs[1].set_ylabel("δ [mN/s]")
    axs[1].set_xlabel("t [s]")
    axs[0].set_title("worst scenarios (largest max|e|)", fontsize=9)
    return save_figure(fig, path)


def plot_attack(signals: Mapping[str, np.ndarray], l: float, bound: float, rate_bound: float,
                path: str | os.PathLike, title: str = "") -> pathlib.Path:  # fmt: skip
    """The worst disturbance found (δ with its bound) and the trajectory it causes (e with ±l,
    f against f^d)."""
    s = {k: np.asarray(v, float) for k, v in signals.items()}
    fig, axs = new_figure(3, 1, sharex=True)
    axs[0].plot(s["t"], s["delta"], color=COLORS["delta"], label="δ (worst found)")
    axs[0].plot(s["t"], s["delta_hat"], color=COLORS["delta_hat"], lw=0.8, label="δ̂")
    for y in (bound, -bound):
        axs[0].axhline(y, color=COLORS["bound"], ls="--", lw=1.0)
    axs[0].set_ylabel("δ [mN/s]")
    axs[0].legend(fontsize=7)
    axs[1].plot(s["t"], s["e"], color=COLORS["e"])
    for y in (l, -l):
        axs[1].axhline(y, color=COLORS["bound"], ls="--", lw=1.0)
    axs[1].set_ylabel("e [mN]")
    axs[2].plot(s["t"], s["f_ref"], color=COLORS["f_ref"], lw=0.9, label="f^d")
    axs[2].plot(s["t"], s["f"], color=COLORS["f"], label="f")
    axs[2].set_ylabel("f [mN]")
    axs[2].set_xlabel("t [s]")
    axs[2].legend(fontsize=7)
    axs[0].set_title(title or f"worst disturbance: max|δ| ≤ {bound:.4g} mN/s, "
                     f"max|δ'| ≤ {rate_bound:.4g} mN/s²", fontsize=9)  # fmt: skip
    return save_figure(fig, path)


def plot_bisection(history: Sequence[Mapping], path: str | os.PathLike) -> pathlib.Path:
    """Best max|e|/l found against the disturbance bound, attack against random search."""
    fig, ax = new_figure()
    for method, marker in (("attack", "o"), ("random", "s")):
        h = sorted((r for r in history if r["method"] == method), key=lambda r: r["bound"])
        if h:
            ax.plot([r["bound"] for r in h], [r["best_ratio"] for r in h], marker=marker,
                    ls="-", label=method)  # fmt: skip
    ax.axhline(1.0, color=COLORS["bound"], ls="--", lw=1.0, label="barrier |e| = l")
    ax.set_yscale("log")  # a broken barrier runs away by orders of magnitude
    ax.set_xlabel("disturbance bound max|δ| [mN/s]")
    ax.set_ylabel("best max|e|/l found")
    ax.legend(fontsize=8)
    return save_figure(fig, path)
