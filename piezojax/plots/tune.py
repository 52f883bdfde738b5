"""Figures of a tuning run: learning curve, test-set distributions before/after, one trajectory
before/after, and the comparison of tuned laws. Pyplot-free (``plots.new_figure``), saved
atomically (``plots.save_figure``). Units: force mN, time s, voltage V, effort V²/s."""

from __future__ import annotations

import os
import pathlib
from collections.abc import Mapping, Sequence

import numpy as np

from piezojax.plots.simulation import COLORS, new_figure, save_figure

BEFORE = dict(color="#7f7f7f", label="initial gains")
AFTER = dict(color=COLORS["f"], label="tuned gains")


def plot_learning_curve(history: Mapping, path: str | os.PathLike, title: str = "") -> pathlib.Path:
    """The objective on each training minibatch and on the validation set, against iterations."""
    fig, ax = new_figure()
    ax.plot(history["iteration"], history["train"], ".-", lw=0.8, ms=3, color=COLORS["f"],
            label="training minibatch")  # fmt: skip
    ax.plot(history["validation_iteration"], history["validation"], "o-", lw=1.2, ms=4,
            color=COLORS["bound"], label="validation set (exact law)")  # fmt: skip
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("objective (1 + effort weight at the initial gains)")
    ax.legend(fontsize=8)
    ax.set_title(title or "learning curve", fontsize=9)
    return save_figure(fig, path)


def _ecdf(ax, x, style, lw=1.4):
    x = np.sort(np.asarray(x, float))
    ax.step(x, np.arange(1, x.size + 1) / x.size, where="post", lw=lw, **style)


def plot_test_distributions(before: Mapping, after: Mapping, l: float, path: str | os.PathLike,
                            title: str = "") -> pathlib.Path:  # fmt: skip
    """Empirical CDFs over the test set of ISE, max|e| (with the barrier l) and the control
    effort, before and after tuning."""
    fig, axes = new_figure(1, 3, figsize=(11.0, 3.6))
    for ax, key, xlabel, log in (
        (axes[0], "ise", "ISE [mN²·s]", True),
        (axes[1], "max_abs_e", "max |e| [mN]", False),
        (axes[2], "ise_u_dot", "effort ∫v² dt [V²/s]", True),
    ):
        _ecdf(ax, before[key], BEFORE)
        _ecdf(ax, after[key], AFTER)
        if log:
            ax.set_xscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("fraction of test scenarios")
    axes[1].axvline(l, color=COLORS["bound"], ls="--", lw=1, label=f"barrier l = {l:g}")
    axes[0].legend(fontsize=8, loc="lower right")
    axes[1].legend(fontsize=8, loc="upper left")
    fig.suptitle(title or "test set before and after tuning", fontsize=9)
    return save_figure(fig, path)


def plot_trajectory_pair(before: Mapping, after: Mapping, l: float, path: str | os.PathLike,
                         title: str = "") -> pathlib.Path:  # fmt: skip
    """One scenario before/after: the error e with the barrier ±l (and a zoom on the first
    0.5 s), the voltage u and its rate v."""
    fig, axes = new_figure(3, 1, figsize=(8.0, 7.2), sharex=False)
    for s, style in ((before, BEFORE), (after, AFTER)):
        t = np.asarray(s["t"])
        axes[0].plot(t, s["e"], lw=0.9, **style)
        z = t <= 0.5
        axes[1].plot(t[z], np.asarray(s["e"])[z], lw=1.1, **style)
        axes[2].plot(t, s["u_dot"], lw=0.8, **style)
    for ax in axes[:2]:
        for sign in (1, -1):
            ax.axhline(sign * l, color=COLORS["bound"], ls="--", lw=0.9)
        ax.set_ylabel("e [mN]")
    axes[0].set_title(title or "a test scenario before and after tuning", fontsize=9)
    axes[0].legend(fontsize=8, loc="upper right")
    axes[1].set_xlabel("t [s] (first 0.5 s)")
    axes[2].set_ylabel("v = u' [V/s]")
    axes[2].set_xlabel("t [s]")
    return save_figure(fig, path)


def plot_law_comparison(rows: Sequence[Mapping], path: str | os.PathLike,
                        title: str = "") -> pathlib.Path:  # fmt: skip
    """Bars of test-set mean ISE, max|e| and effort for each law, initial and tuned gains."""
    fig, axes = new_figure(1, 3, figsize=(11.0, 3.6))
    names = [r["law"] for r in rows]
    x = np.arange(len(rows))
    for ax, key, label in ((axes[0], "mean_ise", "test mean ISE [mN²·s]"),
                           (axes[1], "max_abs_e", "test max |e| [mN]"),
                           (axes[2], "mean_effort", "test mean ∫v² dt [V²/s]")):  # fmt: skip
        ax.bar(x - 0.2, [r["before"][key] for r in rows], 0.4, **BEFORE)
        ax.bar(x + 0.2, [r["after"][key] for r in rows], 0.4, **AFTER)
        ax.set_xticks(x, names)
        ax.set_ylabel(label)
        if key == "mean_ise":
            ax.set_yscale("log")
    axes[0].legend(fontsize=8)
    fig.suptitle(title or "each law tuned by the same machinery, same test set", fontsize=9)
    return save_figure(fig, path)


def plot_search_comparison(gradient: Sequence[Mapping], random: Sequence[Mapping],
                           path: str | os.PathLike, title: str = "") -> pathlib.Path:  # fmt: skip
    """Best training objective against closed-loop simulations: gradient tuning (per seed) and
    random search over the same box (per seed)."""
    fig, ax = new_figure()
    for i, g in enumerate(gradient):
        ax.plot(g["simulations"], g["best"], "-", color=COLORS["f"], lw=1.2,
                label="gradient (best validation gains, training objective)" if i == 0 else None)  # fmt: skip
    for i, r in enumerate(random):
        ax.step(r["simulations"], r["best_so_far"], where="post", color="#7f7f7f", lw=1.0,
                label="random search, best so far" if i == 0 else None)  # fmt: skip
    ax.set_xscale("log")
    ax.set_yscale("log")
    lows = [np.min(g["best"]) for g in gradient] + [np.min(r["best_so_far"]) for r in random]
    top = 3.0 * max(g["best"][0] for g in gradient)  # random search starts far above: cut
    ax.set_ylim(0.9 * min(lows), top)
    ax.set_xlabel("closed-loop simulations (scenarios × candidates or × gradient steps)")
    ax.set_ylabel("training objective")
    ax.legend(fontsize=8)
    ax.set_title(title or "gradient tuning against random search", fontsize=9)
    return save_figure(fig, path)
