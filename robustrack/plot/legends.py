"""Legends clear of the data: an axes' legend that covers a line, a band, a bar or a marker is moved.

:func:`clear_legends` lays the figure out, then for every axes legend (figure legends are outside the
axes by construction) keeps its place if no data of its axes (and of axes stacked on it, a twin) lies
under it, else tries the other corners and edges of the axes, else puts it beside the axes, right of
any twin's labels. It repeats until nothing moves, since a legend moved outside shrinks the axes.
"""

from __future__ import annotations

import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import QuadMesh
from matplotlib.figure import Figure
from matplotlib.legend import Legend
from matplotlib.lines import Line2D
from matplotlib.path import Path
from matplotlib.transforms import Bbox, offset_copy

__all__ = ["below", "clear_legends", "covers_data"]

#: Places tried inside the axes, in this order (matplotlib's location names).
INSIDE = (
    "upper right",
    "upper left",
    "lower left",
    "lower right",
    "center right",
    "center left",
    "upper center",
    "lower center",
)
_PAD = 2.0  # display pixels around a legend that count as covered


def _stack(ax: Axes) -> list[Axes]:
    """``ax`` and the axes drawn in the same place (a twinx/twiny)."""
    fig = ax.get_figure()
    pos = ax.get_position().bounds
    return [a for a in fig.axes if np.allclose(a.get_position().bounds, pos)]


def _line_hits(line: Line2D, box: Bbox) -> bool:
    xy = line.get_transform().transform(np.asarray(line.get_xydata(), dtype=float))
    xy = xy[np.isfinite(xy).all(axis=1)]
    if xy.size == 0:
        return False
    if line.get_linestyle() in ("None", "none", " ", ""):  # markers only: their centres
        return bool(box.count_contains(xy))
    return bool(box.count_contains(xy)) or (len(xy) > 1 and Path(xy).intersects_bbox(box, filled=False))


def covers_data(legend: Legend, renderer: object) -> bool:
    """Whether ``legend`` (at its current place) covers data of its axes or of axes stacked on them.

    Data: lines (reference lines, axhline, too), bands and scatters (collections), bars (patches in data
    coordinates; a full-width span, axhspan, is a background); a heatmap's mesh is not checked.
    """
    box = legend.get_window_extent(renderer).padded(_PAD)
    for ax in _stack(legend.axes):
        for line in ax.get_lines():
            if line.get_visible() and _line_hits(line, box):
                return True
        for coll in ax.collections:
            if not coll.get_visible() or isinstance(coll, QuadMesh):
                continue
            offsets = np.asarray(coll.get_offsets())
            if len(offsets) > 1:  # a scatter: marker centres
                xy = coll.get_offset_transform().transform(offsets)
                if box.count_contains(xy[np.isfinite(xy).all(axis=1)]):
                    return True
                continue
            tr = coll.get_transform()
            if any(p.transformed(tr).intersects_bbox(box, filled=True) for p in coll.get_paths()):
                return True
        for patch in ax.patches:  # bars; full-width spans (axhspan) are backgrounds, not data
            if (
                patch.get_visible()
                and patch.get_data_transform() is ax.transData
                and patch.get_window_extent().overlaps(box)
            ):
                return True
    return False


def _outside(legend: Legend, renderer: object) -> None:
    """Beside the axes, right of everything the axes' stack draws there (a twin's ticks and label).

    The gap is in points from the axes' right edge, so it holds when the layout then narrows the axes.
    """
    ax = legend.axes
    frame = ax.get_window_extent(renderer)
    right = max(a.get_tightbbox(renderer, for_layout_only=True).x1 for a in _stack(ax))
    gap_points = (max(right, frame.x1) - frame.x1) * 72.0 / ax.get_figure().dpi + 4.0
    legend.set_loc("upper left")
    beside = offset_copy(ax.transAxes, ax.get_figure(), x=gap_points, units="points")  # offset_copy's default: inches
    legend.set_bbox_to_anchor((1.0, 1.0), transform=beside)


def _headroom(legend: Legend, renderer: object) -> None:
    """Raise the top of every axes in the stack so the data ends below the legend's height."""
    ax = legend.axes
    share = (legend.get_window_extent(renderer).height + 3 * _PAD) / ax.get_window_extent(renderer).height
    for a in _stack(ax):
        scale = a.yaxis.get_transform()  # data -> scale space (log10 for a log axis)
        lo, hi = scale.transform(np.asarray(a.get_ylim(), dtype=float))
        top = lo + (hi - lo) / max(1.0 - share, 0.2)
        a.set_ylim(*scale.inverted().transform(np.asarray([lo, top])))


#: What :func:`_place` did: left the legend, moved it inside its axes (the layout holds), or changed the
#: layout (raised the axes' top, whose ticks may widen, or put the legend beside the axes).
KEPT, INSIDE_MOVE, RELAID = 0, 1, 2


def _place(legend: Legend, renderer: object) -> int:
    """Move ``legend`` if it covers data; return :data:`KEPT`, :data:`INSIDE_MOVE` or :data:`RELAID`.

    Order: its own place, the other places inside, the top corners after raising the axes' top by the
    legend's height (headroom), beside the axes.
    """
    if legend.get_bbox_to_anchor() is not legend.axes.bbox:
        return KEPT  # anchored by the figure's code (beside or below the axes): placed on purpose
    if not covers_data(legend, renderer):
        return KEPT
    first = legend._loc  # matplotlib has set_loc but no public getter
    for loc in INSIDE:
        legend.set_loc(loc)
        if not covers_data(legend, renderer):
            return INSIDE_MOVE
    if legend.axes.get_aspect() == "auto":  # an equal-aspect axes (a path) would change its shape instead
        limits = [a.get_ylim() for a in _stack(legend.axes)]
        _headroom(legend, renderer)
        for loc in (first, "upper right", "upper left", "upper center"):
            legend.set_loc(loc)
            if not covers_data(legend, renderer):
                return RELAID
        for a, lim in zip(_stack(legend.axes), limits, strict=True):
            a.set_ylim(*lim)
    _outside(legend, renderer)
    return RELAID


def clear_legends(fig: Figure, rounds: int = 3) -> bool:
    """Move every axes legend of ``fig`` off its data (see the module docstring).

    Returns whether the layout of the last draw is final: no move since changed it (a legend moved inside
    its axes leaves every position as it was), so the figure can be written without laying it out again.
    """
    for _ in range(rounds):
        fig.draw_without_rendering()  # runs the layout, so positions are final
        renderer = fig.canvas.get_renderer()
        legends = [a.get_legend() for a in fig.axes if a.get_legend() is not None and a.get_visible()]
        if max([_place(leg, renderer) for leg in legends], default=KEPT) < RELAID:
            return True
    return False


def below(fig: Figure, handles: list, names: list[str], most: int = 4) -> Legend:
    """A figure legend under every axes, in as many columns (up to ``most``) as fit the figure's width."""
    renderer = fig.canvas.get_renderer()
    for ncol in range(min(most, len(handles)), 0, -1):
        legend = fig.legend(handles, names, loc="outside lower center", ncol=ncol)
        if ncol == 1 or legend.get_window_extent(renderer).width <= 0.98 * fig.bbox.width:
            return legend
        legend.remove()
    return legend  # one column: as narrow as it gets
