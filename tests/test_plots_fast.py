"""The cheap figures (``piezojax.plots.render``): min/max decimation keeps what a PNG shows,
figures are drawn once, with a fixed layout that keeps every label inside the figure."""

import numpy as np
import pytest
from matplotlib.figure import Figure

from piezojax.plots import render
from piezojax.plots import simulation as plots


def _signal(n=10_001, seed=0):
    """A noisy random walk with an isolated spike up and one down: peaks a decimation must keep."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 10.0, n)
    y = np.cumsum(rng.standard_normal(n)) * 0.01 + 0.05 * rng.standard_normal(n)
    y[n // 8] += 5.0
    y[3 * n // 4] -= 4.0
    return t, y


def _bins(x, lo, hi, n_bins):
    b = np.clip(np.floor((x - lo) * (n_bins / (hi - lo))), -1, n_bins)
    b[x == hi] = n_bins - 1
    return b


@pytest.mark.parametrize("n_bins", [50, 333, 1000])
def test_decimation_keeps_each_bins_min_max_first_last(n_bins):
    t, y = _signal()
    td, yd = render.decimate(t, y, n_bins)
    assert td.size < t.size and td.size <= 4 * (n_bins + 2)
    # A subset of the samples, in their order, with both ends.
    pos = np.searchsorted(t, td)
    assert np.all(np.diff(pos) > 0) and np.array_equal(t[pos], td) and np.array_equal(y[pos], yd)
    assert pos[0] == 0 and pos[-1] == t.size - 1
    b, bd = _bins(t, t[0], t[-1], n_bins), _bins(td, t[0], t[-1], n_bins)
    for k in np.unique(b):
        m, md = b == k, bd == k
        # Exact equality: decimation selects samples, it computes nothing.
        assert yd[md].min() == y[m].min() and yd[md].max() == y[m].max()
        assert td[md][0] == t[m][0] and td[md][-1] == t[m][-1]
    assert yd.max() == y.max() == y[t.size // 8] and yd.min() == y.min() == y[3 * t.size // 4]


def test_short_or_unordered_lines_are_untouched():
    t, y = _signal(n=400)
    td, yd = render.decimate(t, y, 100)  # 4 samples per column: nothing to gain
    assert np.array_equal(td, t) and np.array_equal(yd, y)
    t, y = _signal()
    u = np.sin(t) * t  # a loop h(u): x goes back and forth, so columns are not time bins
    ud, yd = render.decimate(u, y, 100)
    assert np.array_equal(ud, u) and np.array_equal(yd, y)


def test_nan_gaps_stay_gaps():
    t, y = _signal()
    y[3000:3005] = np.nan  # a gap inside one bin
    y[6000:6400] = np.nan  # a gap spanning bins
    n_bins = 200
    td, yd = render.decimate(t, y, n_bins)
    b, bd = _bins(t, t[0], t[-1], n_bins), _bins(td, t[0], t[-1], n_bins)
    for k in np.unique(b):
        m, md = b == k, bd == k
        assert np.isnan(yd[md]).any() == np.isnan(y[m]).any()
        if np.isfinite(y[m]).any():
            assert np.nanmin(yd[md]) == np.nanmin(y[m]) and np.nanmax(yd[md]) == np.nanmax(y[m])


def test_points_beyond_the_view_keep_the_line_entering_it():
    t, y = _signal()
    lo, hi = 2.0, 3.0
    td, yd = render.decimate(t, y, 100, lo, hi)
    inside = (t >= lo) & (t <= hi)
    first, last = np.flatnonzero(inside)[[0, -1]]
    # The samples on either side of each view edge survive, so the segments that cross it do.
    assert {t[first - 1], t[first], t[last], t[last + 1]} <= set(td)


def _draw(lines, decimate):
    fig, ax = render.new_figure()
    for t, y, kw in lines:
        ax.plot(t, y, **kw)
    if decimate:
        assert render.decimate_lines(fig) == len(lines)
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(int)


def test_decimated_figure_shows_the_same_pixels():
    t, y = _signal()
    t2, y2 = _signal(seed=1)
    lines = [(t, y, dict(lw=1.4)), (t2, y2 + 1.0, dict(lw=0.8, alpha=0.8))]
    full, dec = _draw(lines, False), _draw(lines, True)
    diff = np.abs(full - dec).max(axis=-1)
    # Antialiasing of a redrawn sub-pixel path may shade an edge pixel differently; no pixel may
    # change a lot, and almost none may change at all.
    assert np.mean(diff > 0) < 0.01
    assert np.mean(diff > 64) < 0.001


def test_decimate_lines_leaves_markers_steps_and_bounds_alone():
    t, y = _signal()
    fig, ax = render.new_figure()
    plain = ax.plot(t, y)[0]
    dots = ax.plot(t, y, ".")[0]
    steps = ax.step(t, y)[0]
    bound = ax.axhline(0.5)
    xlim, ylim = ax.get_xlim(), ax.get_ylim()
    assert render.decimate_lines(fig) == 1
    assert plain.get_xdata().size < t.size
    assert dots.get_xdata().size == steps.get_xdata().size == t.size
    assert len(bound.get_xdata()) == 2
    assert ax.get_xlim() == xlim and ax.get_ylim() == ylim  # autoscaled from the full line


def test_fixed_layout_rejects_margins_larger_than_the_figure():
    with pytest.raises(ValueError, match="enlarge figsize"):
        render.new_figure(3, 1, figsize=(2.0, 1.0))
    with pytest.raises(ValueError, match="layout"):
        render.new_figure(layout="tight")


@pytest.fixture()
def recorded(monkeypatch):
    """Every figure that ``plots.simulation`` saves, and how often each was drawn."""
    figures, draws = [], {}
    real_save, real_draw = plots.save_figure, Figure.draw

    def save(fig, path):
        figures.append(fig)
        return real_save(fig, path)

    def draw(self, renderer):
        draws[id(self)] = draws.get(id(self), 0) + 1
        return real_draw(self, renderer)

    monkeypatch.setattr(plots, "save_figure", save)
    monkeypatch.setattr(Figure, "draw", draw)
    return figures, draws


def test_simulation_figures_drawn_once_with_every_label_inside(recorded, tmp_path):
    t, y = _signal(n=3001)
    small = 1e-4 * y  # six-character tick labels (0.0002) on the left
    s = {k: y for k in ("f", "f_ref", "f_hat", "h", "h_hat", "u", "delta", "delta_hat")}
    s.update(t=t, e=small, u_dot=1e3 * y, sigma1=y, sigma1_arg=2 * y, sigma2=y, sigma2_arg=y)
    paths = plots.plot_simulation(s, tmp_path, l=0.65, M1=7.1, M2=16.0, title="a title")
    figures, draws = recorded
    assert len(figures) == len(paths) == 7
    assert all(draws[id(f)] == 1 for f in figures)  # no layout pass before the real draw
    for fig in figures:
        renderer = fig.canvas.get_renderer()
        box = fig.bbox
        for text in _drawn_texts(fig):
            bb = text.get_window_extent(renderer)
            # One pixel of slack: glyph extents are rounded to whole pixels.
            assert bb.x0 >= box.x0 - 1 and bb.x1 <= box.x1 + 1, text.get_text()
            assert bb.y0 >= box.y0 - 1 and bb.y1 <= box.y1 + 1, text.get_text()


def _drawn_texts(fig):
    """The texts a draw of ``fig`` puts on the canvas: titles, axis labels, legends, and the
    tick labels inside each axis' view (matplotlib keeps spare ticks it does not draw)."""
    out = [fig._suptitle] if fig._suptitle is not None else []
    for ax in fig.axes:
        out += [ax.title, ax.xaxis.label, ax.yaxis.label, *ax.texts]
        if ax.get_legend() is not None:
            out += ax.get_legend().get_texts()
        for axis in (ax.xaxis, ax.yaxis):
            lo, hi = sorted(axis.get_view_interval())
            for tick in axis.get_major_ticks():
                if lo <= tick.get_loc() <= hi:
                    out += [t for t in (tick.label1, tick.label2) if t.get_visible()]
    return [t for t in out if t.get_visible() and t.get_text().strip()]


def test_labels_wider_than_the_margins_widen_them(recorded, tmp_path):
    figures, draws = recorded
    t, y = _signal(n=500)
    fig, ax = render.new_figure(margins=render.Margins(left=0.2))
    ax.plot(t, -12_345.6 * (1 + y))  # tick labels such as −12000, far wider than 0.2 in
    ax.set_ylabel("a wide quantity [mN]")
    figures.append(fig)
    render.save_figure(fig, tmp_path / "wide.png")
    assert draws[id(fig)] == 2  # drawn, found too narrow, widened, drawn again
    renderer = fig.canvas.get_renderer()
    assert all(t.get_window_extent(renderer).x0 >= -1 for t in _drawn_texts(fig))
