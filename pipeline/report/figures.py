"""matplotlib figures of the report, each returned as a base64 PNG for an <img> tag.

matplotlib is the optional extra ``dfpipe[report]`` and is imported here only. Figures are
made with ``matplotlib.figure.Figure`` and the Agg canvas directly (no pyplot): no global
state, no GUI backend, nothing left open between figures.
"""

from __future__ import annotations

import base64
import gc
import io
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from functools import cache

import numpy as np

from ..errors import MissingExtra

__all__ = [
    "Figure",
    "MissingMatplotlib",
    "emptied",
    "figure",
    "gc_paused",
    "max_points",
    "png_base64",
    "require_matplotlib",
    "reusing_figures",
    "row_labels",
]

INSTALL_HINT = "the report needs matplotlib: pip install 'dfpipe[report]'"
DPI = 90
XLABEL_BELOW_IN = 0.264  # the x label's top below its axes (inches), as matplotlib puts it
COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#17becf")


class MissingMatplotlib(MissingExtra):
    """matplotlib, the extra ``dfpipe[report]``, is not installed."""


def require_matplotlib() -> None:
    """Raise MissingMatplotlib with the install command when matplotlib is absent."""
    try:
        import matplotlib  # noqa: F401
    except ImportError as exc:
        raise MissingMatplotlib(INSTALL_HINT) from exc


@contextmanager
def gc_paused() -> Iterator[None]:
    """No cyclic garbage collection while the figures are drawn.

    matplotlib makes hundreds of thousands of small objects per page, which set off a full
    collection again and again (a fifth of the page's time); the figures' cycles are freed
    by the collection after it.
    """
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def Figure(width: float, height: float):
    """A new matplotlib Figure (inches) on an Agg canvas.

    No layout engine: constrained layout measured every tick label and took two thirds of
    the report's time; the fixed margins of ``figure`` are enough for these plots.
    """
    require_matplotlib()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure as _Figure

    fig = _Figure(figsize=(width, height), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def figure(
    nrows: int,
    ncols: int,
    width: float,
    height: float,
    *,
    left: float = 0.75,
    right: float = 0.15,
    top: float = 0.3,
    bottom: float = 0.5,
    hspace: float = 0.35,
    wspace: float = 0.25,
    **kw,
):
    """(fig, axes array (nrows, ncols)) with shared defaults; margins in inches.

    Within ``reusing_figures``, a figure of the same layout already saved is handed out
    again, emptied (``emptied``).
    """
    key = (nrows, ncols, width, height, left, right, top, bottom, hspace, wspace)
    key += tuple(sorted(kw.items()))
    if _spare is not None and key in _spare:
        return emptied(_spare.pop(key))
    fig = Figure(width, height)
    grid = dict(
        left=left / width,
        right=1 - right / width,
        top=1 - top / height,
        bottom=bottom / height,
        hspace=hspace,
        wspace=wspace,
    )
    import matplotlib

    # A fixed title height (just above the axes, as no tick labels are at the top): with
    # the automatic one every axes measured its x axis, making ticks for it, at each draw.
    with matplotlib.rc_context({"axes.titley": 1.0}):
        axes = fig.subplots(nrows, ncols, squeeze=False, gridspec_kw=grid, **kw)
    from matplotlib.transforms import ScaledTranslation

    for ax in axes.flat:
        # The x label at a fixed distance below the axes, where matplotlib puts it below
        # one row of 8 pt tick labels: placing it itself, matplotlib measured the tick
        # labels of every axes sharing x at each draw (a twelve-panel figure: 144 times).
        below = ScaledTranslation(0, -XLABEL_BELOW_IN, fig.dpi_scale_trans)
        ax.xaxis.set_label_coords(0.5, 0.0, transform=ax.transAxes + below)
        ax.grid(True, lw=0.4, alpha=0.5)
        ax.tick_params(labelsize=8)
        # Few ticks: making tick objects is most of the time of a many-panel figure.
        ax.xaxis.set_major_locator(_in_view_locator(5))
        ax.yaxis.set_major_locator(_in_view_locator(3))
    fig._dfpipe_axes, fig._dfpipe_layout = axes, key  # for emptied() and png_base64
    return fig, axes


_spare: dict[tuple, object] | None = None  # saved figures by layout, in reusing_figures


@contextmanager
def reusing_figures() -> Iterator[None]:
    """Within it, a figure of ``figure`` is kept once ``png_base64`` has saved it (unless
    axes were added to it, e.g. a colorbar) and handed out emptied for the next figure of
    its layout, e.g. ω after the Euler angles, the ensembles after the wing angles.
    Nothing is kept after it."""
    global _spare
    outer, _spare = _spare, {}
    try:
        yield
    finally:
        _spare = outer


def emptied(fig):
    """``fig`` (made by ``figure``, saved) with its axes emptied for the next figure of the
    same layout, and its axes array (nrows, ncols).

    The axes keep their tick objects and styling: making the axes and their ticks anew was
    a third of a figure's time. Removed: every artist drawn in them, legends, titles and
    labels; limits are autoscaled again, the colour cycle restarts and the locators are the
    ones ``figure`` sets.
    """
    import matplotlib

    for ax in fig.axes:
        for art in [*ax.lines, *ax.collections, *ax.patches, *ax.texts, *ax.images]:
            art.remove()
        if ax.legend_ is not None:
            ax.legend_.remove()
        for loc in ("left", "center", "right"):
            ax.set_title("", loc=loc)
        for label in (ax.xaxis.label, ax.yaxis.label):  # set_title("") resets its own font
            label.set_text("")
            label.set_fontsize(matplotlib.rcParams["axes.labelsize"])
        ax.set_prop_cycle(None)  # the next line's default colour is the first again
        ax.relim()
        ax.autoscale(True)
        ax.set_aspect("auto")
        ax.xaxis.set_major_locator(_in_view_locator(5))
        ax.yaxis.set_major_locator(_in_view_locator(3))
    for leg in list(fig.legends):
        leg.remove()
    return fig, fig._dfpipe_axes


@cache
def _in_view_class() -> type:
    from matplotlib.ticker import MaxNLocator

    class InView(MaxNLocator):
        """MaxNLocator without the ticks beyond the view limits it adds."""

        def __call__(self):
            locs = np.asarray(super().__call__())
            lo, hi = sorted(self.axis.get_view_interval())
            eps = 1e-9 * (hi - lo)
            return locs[(locs >= lo - eps) & (locs <= hi + eps)]

    return InView


def _in_view_locator(nbins: int):
    """matplotlib's MaxNLocator(nbins) without the ticks beyond the view limits it adds
    (about a third of them): they are never drawn, but matplotlib makes a tick object, five
    artists, for each."""
    return _in_view_class()(nbins)


def legend_above(ax, ncol: int) -> None:
    """The axes' legend in one row just above it, right-aligned, off the data."""
    ax.legend(
        fontsize=7,
        loc="lower right",
        bbox_to_anchor=(1.0, 1.0),
        ncol=ncol,
        frameon=False,
        borderaxespad=0.1,
    )


def figure_legend(fig, ax, ncol: int) -> None:
    """The legend of ``ax`` (e.g. the stations, the same in every panel) once, centred at
    the top of the figure, above the panels' titles (give the figure top=0.6)."""
    handles, labels = ax.get_legend_handles_labels()
    fig.legend(
        handles, labels, loc="upper center", bbox_to_anchor=(0.5, 1.0), ncol=ncol, fontsize=8,
        frameon=False,
    )  # fmt: skip


def png_base64(fig) -> str:
    """The figure as a base64 PNG (no data: prefix)."""
    buf = io.BytesIO()
    # Light compression: level 6 (the default) took a quarter of the report's time for
    # pages 30 % smaller.
    fig.savefig(buf, format="png", dpi=DPI, pil_kwargs={"compress_level": 1})
    axes = getattr(fig, "_dfpipe_axes", None)
    if _spare is not None and axes is not None and len(fig.axes) == axes.size:
        _spare[fig._dfpipe_layout] = fig
    return base64.b64encode(buf.getvalue()).decode("ascii")


def lines(
    ax,
    t: np.ndarray,
    series: Mapping[str, np.ndarray],
    *,
    styles: Sequence[Mapping] | None = None,
) -> None:
    """One line per series over t (NaN breaks a line, so gaps show as gaps)."""
    for i, (label, y) in enumerate(series.items()):
        st = dict(styles[i]) if styles else {}
        st.setdefault("color", COLORS[i % len(COLORS)])
        st.setdefault("lw", 0.9)
        ax.plot(t, y, label=label, **st)


def bands(ax, items: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, str]]) -> None:
    """Filled bands from lo to hi over x, one colour each, as one PolyCollection.

    items : [(x (N,), lo (N,), hi (N,), colour)]; a band breaks where x, lo or hi is NaN.
    (One fill_between per band made a third of a twelve-panel figure's time.)
    """
    from matplotlib.collections import PolyCollection

    verts, colors = [], []
    for x, lo, hi, color in items:
        ok = np.isfinite(x) & np.isfinite(lo) & np.isfinite(hi)
        d = np.diff(np.concatenate([[0], ok.astype(np.int8), [0]]))
        for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True):
            if b - a >= 2:
                xs = np.concatenate([x[a:b], x[a:b][::-1]])
                verts.append(np.column_stack([xs, np.concatenate([hi[a:b], lo[a:b][::-1]])]))
                colors.append(color)
    if verts:
        ax.add_collection(PolyCollection(verts, facecolors=colors, alpha=0.15, linewidths=0))


def max_points(ax) -> int:
    """Samples worth drawing per line across ``ax``: two per pixel column (a bucket's
    smallest and largest value, as ``data.decimate_index`` keeps them); the eye cannot tell
    more, and the 2,000 of ``data.MAX_POINTS`` are three times that for a panel a third of
    the page wide."""
    fig = ax.get_figure()
    return max(2 * round(ax.get_position().width * fig.get_figwidth() * fig.dpi), 100)


def row_labels(ax, labels: Sequence[str], *, fontsize: float) -> None:
    """Label the rows of an image drawn with rows at y = 0, 1, … at the axes' left edge.

    As text, not as y tick labels: each tick label is a tick object (five artists) to make
    and draw, most of the time of a heat map with a row per marker.
    """
    from matplotlib.ticker import NullLocator
    from matplotlib.transforms import offset_copy

    ax.yaxis.set_major_locator(NullLocator())
    at = offset_copy(ax.get_yaxis_transform(), fig=ax.figure, x=-3.5, units="points")
    for i, label in enumerate(labels):
        ax.text(0, i, label, transform=at, ha="right", va="center", fontsize=fontsize)


def vline(ax, x: float) -> None:
    """A thin black vertical line at x over the axes' height (axvline, without its rescale
    of every line already there)."""
    ax.plot([x, x], [0, 1], transform=ax.get_xaxis_transform(), color="k", lw=0.5,
            scalex=False, scaley=False)  # fmt: skip


def shade(ax, t: np.ndarray, mask: np.ndarray, *, color: str, label: str) -> None:
    """Shade the spans of t where mask is True (e.g. mirrored Euler branch)."""
    if not np.any(mask):
        return
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1
    for k, (a, b) in enumerate(zip(starts, stops, strict=True)):
        ax.axvspan(t[a], t[b], color=color, alpha=0.15, lw=0, label=label if k == 0 else None)
