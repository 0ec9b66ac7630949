"""The figures' common style: the paper's colours, 8 pt text for a two-column page, print resolution.

One module below :mod:`robustrack.plot.figures`, :mod:`robustrack.plot.robust` and :mod:`robustrack.plot.sweep`, so
that each draws in the same style without importing another.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # headless

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

__all__ = ["BLUE", "COLOURS", "DPI", "GREEN", "GREY", "RED", "STYLE", "panel_grid", "plt"]

BLUE, RED, GREEN, GREY = "#1f4fd1", "#d62728", "#2ca02c", "#555555"
COLOURS = (BLUE, RED, GREEN, "#ff7f0e", "#9467bd")  # the paper's three, then two more for a 3-link arm
STYLE = {
    "font.size": 8,
    "axes.titlesize": 8,
    "axes.labelsize": 8,
    "legend.fontsize": 7,
    "xtick.labelsize": 7,
    "ytick.labelsize": 7,
    "lines.linewidth": 1.0,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "legend.framealpha": 0.85,
}
#: Dots per inch of a raster (PNG) figure: print quality.
DPI = 300


def panel_grid(rows: int, cols: int, height: float) -> tuple[Figure, np.ndarray]:
    # One column (3.5 in) per panel column, at most the page's width (7 in).
    fig, axes = plt.subplots(rows, cols, figsize=(min(7.0, 3.5 * cols), height), squeeze=False, layout="constrained")
    return fig, axes
