"""Figures: one simulation's panels, the letter's figures with the published curves overlaid,
parameter-set and controller comparisons, and the hysteresis loop.

Matplotlib with the Agg canvas and no pyplot: every figure is a ``matplotlib.figure.Figure``
owned by the function that draws it, so nothing leaks into global state. Figures are saved
atomically (``io.atomic_path``). Units: time s, force mN, voltage V, rates V/s (SPEC header).
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Collection, Mapping, Sequence

import numpy as np

from piezojax import io
from piezojax.plots.render import (  # noqa: F401  (DPI, FIGSIZE: re-exported)
    DPI,
    FIGSIZE,
    SUPTITLE_IN,
    TITLE_IN,
    Margins,
    new_figure,
    save_figure,
)

#: Colours by role, so that a signal looks the same in every figure.
COLORS = dict(
    f="#1f77b4", f_ref="#222222", f_hat="#ff7f0e", delta="#2ca02c", delta_hat="#d62728",
    h="#9467bd", h_hat="#ff7f0e", e="#1f77b4", u="#1f77b4", u_dot="#8c564b", bound="#d62728",
    arg="#7f7f7f", published="#000000",
)  # fmt: skip

#: Style of a published curve drawn over ours: thin, dashed, black.
PUBLISHED_STYLE = dict(color=COLORS["published"], lw=0.9, ls=(0, (4, 3)), alpha=0.85)


def _np(signals: Mapping[str, object]) -> dict[str, np.ndarray]:
    return {k: np.asarray(v, dtype=float) for k, v in signals.items()}


def _bounds(ax, t, level: float, label: str, color=COLORS["bound"]) -> None:
    ax.axhline(level, color=color, lw=1.0, ls="--", label=label)
    ax.axhline(-level, color=color, lw=1.0, ls="--")


def _limit_to_bound(ax, arg: np.ndarray, M: float) -> None:
    """Keep the ±M band readable: if the argument's spikes dwarf M, cut the axes at ±2.5 M."""
    peak = float(np.nanmax(np.abs(arg))) if arg.size else 0.0
    if peak > 3.0 * M:
        ax.set_ylim(-2.5 * M, 2.5 * M)
        ax.text(0.01, 0.03, f"argument peaks at {peak:.3g} (off the axes)", transform=ax.transAxes,
                fontsize=7, color=COLORS["arg"])  # fmt: skip


def _finish(ax, xlabel: str | None, ylabel: str, legend: bool = True, loc="best") -> None:
    if xlabel:
        ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if legend and ax.get_legend_handles_labels()[0]:
        ax.legend(loc=loc, fontsize=8, framealpha=0.85)


#: The files of ``plot_simulation``, in the order it draws them.
SIMULATION_FIGURES = ("force.png", "error.png", "control.png", "hysteresis.png",
                      "observer_errors.png", "saturations.png", "hysteresis_loop.png")  # fmt: skip


def plot_simulation(
    signals: Mapping[str, np.ndarray],
    out_dir: str | os.PathLike,
    *,
    l: float,
    M1: float | None = None,
    M2: float | None = None,
    title: str = "",
    only: Collection[str] | None = None,
) -> list[pathlib.Path]:
    """Write the panels of one run as PNGs into ``out_dir`` and return their paths.

    ``signals``: the trajectory's signals (``Trajectory.signals`` or a dict of arrays with the
    names of ``piezojax.SIGNAL_NAMES``; missing names skip their panels). ``l`` [mN] the
    barrier half-width; ``M1``, ``M2`` [mN/s] the saturation bounds, drawn when given and the
    σ signals are not identically zero (the baselines leave them zero). Files: ``force.png``,
    ``error.png``, ``control.png``, ``hysteresis.png``, ``observer_errors.png``,
    ``saturations.png``, ``hysteresis_loop.png``; ``only`` (file names) draws those alone.
    """
    s = _np(signals)
    out = io.ensure_dir(out_dir)  # not a staging directory that Ctrl-C discarded (io)
    t = s["t"]
    head = (title + ": ") if title else ""
    paths: list[pathlib.Path] = []

    def want(name: str) -> bool:
        return only is None or name in only

    # Force, reference, estimate; disturbance on its own axis below.
    if want("force.png"):
        fig, (ax, ax2) = new_figure(2, 1, sharex=True, figsize=(8, 5.5))
        ax.plot(t, s["f_ref"], color=COLORS["f_ref"], lw=1.0, ls="--", label="$f^d$ reference")
        ax.plot(t, s["f"], color=COLORS["f"], lw=1.4, label="$f$ force")
        if "f_hat" in s:
            ax.plot(t, s["f_hat"], color=COLORS["f_hat"], lw=1.0, alpha=0.8, label=r"$\hat f$")
        _finish(ax, None, "force [mN]")
        ax.set_title(head + "force tracking")
        ax2.plot(t, s["delta"], color=COLORS["delta"], lw=1.2, label=r"$\delta$ disturbance")
        if "delta_hat" in s:
            ax2.plot(t, s["delta_hat"], color=COLORS["delta_hat"], lw=1.0, label=r"$\hat\delta$")
        _finish(ax2, "time [s]", "disturbance [mN/s]")
        paths.append(save_figure(fig, out / "force.png"))

    # Tracking error with the barrier, full horizon and the first 0.1 s.
    if want("error.png"):
        fig, (ax, ax2) = new_figure(
            1, 2, figsize=(10, 4.2), margins=Margins(wspace=1.25)
        )  # long title
        for a, stop in ((ax, None), (ax2, 0.1)):
            m = slice(None) if stop is None else t <= stop + 1e-12
            a.plot(t[m], s["e"][m], color=COLORS["e"], lw=1.3, label="$e = f - f^d$")
            _bounds(a, t, l, f"$\\pm l$ = ±{l:g}")
            _finish(a, "time [s]", "error [mN]", legend=stop is None)
        ax.set_title(head + "tracking error")
        ax2.set_title("first 0.1 s")
        paths.append(save_figure(fig, out / "error.png"))

    # Control: voltage and its rate.
    if want("control.png"):
        fig, (ax, ax2) = new_figure(2, 1, sharex=True, figsize=(8, 5.5))
        ax.plot(t, s["u"], color=COLORS["u"], lw=1.3)
        _finish(ax, None, "voltage $u$ [V]", legend=False)
        ax.set_title(head + "control")
        ax2.plot(t, s["u_dot"], color=COLORS["u_dot"], lw=1.0)
        _finish(ax2, "time [s]", "$v = u'$ [V/s]", legend=False)
        paths.append(save_figure(fig, out / "control.png"))

    # Hysteresis state and estimate.
    if want("hysteresis.png"):
        fig, ax = new_figure()
        ax.plot(t, s["h"], color=COLORS["h"], lw=1.4, label="$h$")
        if "h_hat" in s:
            ax.plot(t, s["h_hat"], color=COLORS["h_hat"], lw=1.0, ls="--", label=r"$\hat h$")
        _finish(ax, "time [s]", "hysteresis $h$ [µm]")
        ax.set_title(head + "hysteresis and its estimate")
        paths.append(save_figure(fig, out / "hysteresis.png"))

    # Observer errors.
    if want("observer_errors.png") and all(k in s for k in ("f_hat", "h_hat", "delta_hat")):
        fig, axes = new_figure(3, 1, sharex=True, figsize=(8, 6.5))
        rows = (
            ("f_hat", "f", r"$\hat f - f$ [mN]"),
            ("h_hat", "h", r"$\hat h - h$ [µm]"),
            ("delta_hat", "delta", r"$\hat\delta - \delta$ [mN/s]"),
        )
        for a, (est, true, lab) in zip(axes, rows, strict=True):
            a.plot(t, s[est] - s[true], color=COLORS[est], lw=1.1)
            a.axhline(0.0, color="k", lw=0.6)
            _finish(a, None, lab, legend=False)
        axes[-1].set_xlabel("time [s]")
        axes[0].set_title(head + "observer errors (estimate − true)")
        paths.append(save_figure(fig, out / "observer_errors.png"))

    # Saturations: argument, output and bound (only where the law has them).
    has_sigma = all(k in s for k in ("sigma1", "sigma2")) and (
        np.any(s["sigma1"] != 0) or np.any(s["sigma2"] != 0)
    )
    if has_sigma and want("saturations.png"):
        fig, axes = new_figure(2, 1, sharex=True, figsize=(8, 5.5))
        for a, i, M in ((axes[0], 1, M1), (axes[1], 2, M2)):
            a.plot(t, s[f"sigma{i}_arg"], color=COLORS["arg"], lw=1.0, label=f"argument of σ{i}")
            a.plot(t, s[f"sigma{i}"], color=COLORS["u"], lw=1.3, label=f"σ{i}")
            if M is not None:
                _bounds(a, t, M, f"$\\pm M_{i}$ = ±{M:g}")
                _limit_to_bound(a, s[f"sigma{i}_arg"], M)
            _finish(a, None, f"σ{i} [mN/s]")
        axes[-1].set_xlabel("time [s]")
        axes[0].set_title(head + "saturations")
        paths.append(save_figure(fig, out / "saturations.png"))

    if want("hysteresis_loop.png"):
        paths.append(plot_hysteresis_loop(s, out / "hysteresis_loop.png", title=title))
    return paths


def plot_hysteresis_loop(
    signals: Mapping[str, np.ndarray], path: str | os.PathLike, *, title: str = ""
) -> pathlib.Path:
    """The hysteresis loop $h$ against $u$, coloured by time (the letter has no such figure)."""
    s = _np(signals)
    fig, ax = new_figure(figsize=(6.5, 5.0))
    pts = ax.scatter(s["u"], s["h"], c=s["t"], s=2.0, cmap="viridis", lw=0)
    ax.plot(s["u"], s["h"], color="k", lw=0.3, alpha=0.4)
    ax.plot(s["u"][0], s["h"][0], "o", color="k", ms=5, label="t = 0")
    cb = fig.colorbar(pts, ax=ax)
    cb.set_label("time [s]")
    _finish(ax, "voltage $u$ [V]", "hysteresis $h$ [µm]")
    ax.set_title((title + ": " if title else "") + "hysteresis loop $h(u)$")
    return save_figure(fig, path)


def _overlay(ax, published: Mapping[str, np.ndarray] | None, key: str, label: bool) -> None:
    """Draw the published curve ``key`` (a dict with ``t_<key>``, ``y_<key>``) thin and dashed."""
    if published is None or f"t_{key}" not in published:
        return
    ax.plot(
        np.asarray(published[f"t_{key}"]),
        np.asarray(published[f"y_{key}"]),
        label="published" if label else None,
        **PUBLISHED_STYLE,
    )


def plot_panels(
    panels: Sequence[Mapping],
    path: str | os.PathLike,
    *,
    title: str = "",
    ncols: int = 1,
    sharex: bool = True,
    figsize=None,
) -> pathlib.Path:
    """A figure of panels (row-major on a grid of ``ncols`` columns), each ours in colour with
    the published curve overlaid thin and dashed.

    ``panels``: one mapping per panel with ``curves`` (a list of ``(t, y, label, published_key,
    style)``; ``published_key`` names the curve in ``published``, or ``None``), ``published``
    (the panel's ``.npz`` contents or ``None``), ``ylabel``, and optionally ``bounds`` (a list
    of ``(level, label)`` drawn at ±level), ``xlim``, ``ylim`` and ``title``.
    """
    n = len(panels)
    nrows = -(-n // ncols)
    if figsize is None:
        figsize = (8.0 if ncols == 1 else 6.0 * ncols, 2.7 * nrows + 0.7)
    titled = any(p.get("title") for p in panels)  # a panel title needs room above its axes
    margins = Margins(
        top=TITLE_IN * titled + SUPTITLE_IN * bool(title) + 0.12,
        hspace=(0.18 if sharex else Margins.hspace) + TITLE_IN * titled,
    )
    fig, axes = new_figure(nrows, ncols, sharex=sharex, figsize=figsize, margins=margins)
    axes = np.atleast_1d(axes).reshape(-1)
    for ax in axes[n:]:
        ax.set_visible(False)
    for k, (ax, p) in enumerate(zip(axes, panels, strict=False)):
        xlim = p.get("xlim")
        first = True
        for t, y, label, key, style in p["curves"]:
            t, y = np.asarray(t), np.asarray(y)
            m = slice(None) if xlim is None else (t >= xlim[0] - 1e-12) & (t <= xlim[1] + 1e-12)
            ax.plot(t[m], y[m], label=label, **dict(dict(lw=1.4), **style))
            if key is not None:
                _overlay(ax, p.get("published"), key, first)
                first = False
        for level, label in p.get("bounds", ()):
            _bounds(ax, None, level, label)
        if xlim is not None:
            ax.set_xlim(*xlim)
        if p.get("ylim") is not None:
            ax.set_ylim(*p["ylim"])
        if p.get("title"):
            ax.set_title(p["title"], fontsize=10)
        last_row = k + ncols >= n
        _finish(ax, "time [s]" if (last_row or not sharex) else None, p["ylabel"])
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


def plot_comparison(
    runs: Mapping[str, Mapping[str, np.ndarray]],
    path: str | os.PathLike,
    *,
    rows: Sequence[tuple[str, str]],
    title: str = "",
    reference: str | None = None,
    bounds: Mapping[str, float] | None = None,
    xlims: Sequence[tuple[float, float] | None] | None = None,
) -> pathlib.Path:
    """Several runs on shared axes: one row per ``(signal, ylabel)`` in ``rows``.

    ``runs`` maps a legend label to that run's signals. A signal name may be a derived one:
    ``"abs_e"`` ($|e|$) or ``"int_abs_e"`` ($\\int_0^t |e|\\,d\\tau$, trapezoidal). ``reference``
    names a signal drawn once, black dashed, from the first run (e.g. ``"f_ref"``) in the row
    of the same signal family (``"f"``). ``bounds`` maps a row's signal to a ±level drawn dashed.
    ``xlims``: optional time window per row (e.g. a zoom on the transient; ``None`` = all).
    """
    xlims = [None] * len(rows) if xlims is None else list(xlims)
    zoomed = any(x is not None for x in xlims)
    fig, axes = new_figure(len(rows), 1, sharex=not zoomed, figsize=(8, 2.8 * len(rows) + 0.6))
    axes = np.atleast_1d(axes)
    palette = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b"]
    for ax, (name, ylabel), xlim in zip(axes, rows, xlims, strict=True):
        for i, (label, sig) in enumerate(runs.items()):
            s = _np(sig)
            y = derived_signal(s, name)
            m = slice(None) if xlim is None else (s["t"] >= xlim[0]) & (s["t"] <= xlim[1] + 1e-12)
            ax.plot(s["t"][m], y[m], color=palette[i % len(palette)], lw=1.2, label=label)
        if xlim is not None:
            ax.set_xlim(*xlim)
        if reference is not None and name == "f":
            first = _np(next(iter(runs.values())))
            ax.plot(first["t"], first[reference], color="k", lw=0.9, ls="--", label="$f^d$")
        if bounds and name in bounds:
            _bounds(ax, None, bounds[name], f"±{bounds[name]:g}")
        _finish(ax, "time [s]" if (zoomed or ax is axes[-1]) else None, ylabel)
    if title:
        axes[0].set_title(title)
    return save_figure(fig, path)


def derived_signal(s: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    """A signal by name, or ``abs_e`` = $|e|$, ``int_abs_e`` = $\\int_0^t |e|$ (trapezoidal)."""
    if name == "abs_e":
        return np.abs(s["e"])
    if name == "int_abs_e":
        ae = np.abs(s["e"])
        inc = 0.5 * (ae[1:] + ae[:-1]) * np.diff(s["t"])
        return np.concatenate([[0.0], np.cumsum(inc)])
    return np.asarray(s[name])
