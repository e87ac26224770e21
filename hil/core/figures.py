"""The one look of every figure of the stack (matplotlib, Agg: files only, no screen needed).

`styled` builds a figure under `STYLE`, `save` writes it; every axis label carries its unit in
parentheses ("(-)" for a dimensionless quantity); `place_legend` puts a legend where it covers
no data, or outside the axes; `bin_edges` bins a histogram on a measurement quantum. The
figures themselves live with what they show (`hil.design.plots`, `hil.analysis.plots`,
`hil.campaign.report`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any, ParamSpec, TypeVar

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.legend import Legend  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.transforms import Bbox  # noqa: E402

__all__ = ["COLOR", "STYLE", "bin_edges", "covers_data", "place_legend", "save", "styled"]

STYLE: dict[str, Any] = {
    "font.size": 9, "axes.titlesize": 10, "axes.labelsize": 9, "legend.fontsize": 8,
    "xtick.labelsize": 8, "ytick.labelsize": 8, "figure.titlesize": 11,
    "axes.grid": True, "grid.alpha": 0.3, "grid.linewidth": 0.6, "lines.linewidth": 1.2,
    "axes.spines.top": False, "axes.spines.right": False, "legend.framealpha": 0.9,
    "mathtext.fontset": "dejavusans", "savefig.dpi": 150,
}
DPI = 150
#: The same quantity has the same colour in every figure.
COLOR = {"reference": "k", "filtered": "tab:orange", "position": "tab:blue",
         "error": "tab:red", "u": "tab:green", "rtt": "tab:purple", "band": "tab:green",
         "fit": "tab:red", "data": "tab:blue", "mark": "0.25"}

P = ParamSpec("P")
R = TypeVar("R")


def styled(build: Callable[P, R]) -> Callable[P, R]:
    """Run a figure builder under `STYLE` (rcParams are read when artists are made)."""

    @functools.wraps(build)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        with plt.rc_context(STYLE):
            return build(*args, **kwargs)

    return wrapper


def save(fig: Figure, path: str | Path) -> Path:
    """Write the figure as PNG and free it."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    with plt.rc_context(STYLE):
        fig.savefig(out, dpi=DPI)
    plt.close(fig)
    return out


# ---- legends that cover no data --------------------------------------------------------------

def _data_artists(ax: Axes) -> list[Any]:
    return [a for a in (*ax.lines, *ax.patches, *ax.collections) if a.get_visible()]


def covers_data(ax: Axes, box: Bbox) -> bool:
    """Whether a display-space box overlaps any line (its path, not only its vertices), bar,
    filled area or text of the axes."""
    clip = ax.get_window_extent()
    renderer = ax.figure.canvas.get_renderer()  # type: ignore[attr-defined]
    # text in the axes (labels of points, notes) is content too
    if any(text.get_visible() and text.get_window_extent(renderer).overlaps(box)
           for text in ax.texts):
        return True
    for artist in _data_artists(ax):
        if isinstance(artist, Line2D):
            path = artist.get_transform().transform_path(artist.get_path())
            # a line's markers are points on the path: the path test finds them too
            if path.intersects_bbox(box, filled=False):
                return True
        else:
            extent = artist.get_window_extent()
            if not (np.all(np.isfinite(extent.bounds)) and extent.overlaps(clip)):
                continue
            paths = artist.get_paths() if hasattr(artist, "get_paths") else [artist.get_path()]
            transform = artist.get_transform()
            for p in paths:
                if transform.transform_path(p).intersects_bbox(box, filled=True):
                    return True
    return False


def place_legend(ax: Axes, *args: Any, **kwargs: Any) -> Legend | None:
    """A legend in the first free corner (or edge) of the axes; outside, right of the axes,
    when every place inside covers data; None when nothing has a label. Call it after the data
    and the axis limits are set."""
    if not args and not ax.get_legend_handles_labels()[0]:
        return None
    fig = ax.figure
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    for loc in ("upper right", "upper left", "lower right", "lower left", "center right",
                "center left", "upper center", "lower center"):
        legend = ax.legend(*args, loc=loc, **kwargs)
        fig.canvas.draw()  # the legend's size and the data's places in pixels
        if not covers_data(ax, legend.get_window_extent(renderer)):
            return legend
        legend.remove()
    return ax.legend(*args, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0,
                     **kwargs)


def bin_edges(x: np.ndarray, quantum: float = 0.0, max_bins: int = 250) -> np.ndarray:
    """Histogram edges for RTT samples: the Freedman–Diaconis width, rounded to a whole number
    of `quantum` (the samples' resolution, 0 if exact) with edges between its steps, so no bin
    holds one step more than its neighbour."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size < 2 or np.ptp(x) == 0:
        q = quantum or 1e-3
        centre = float(x[0]) if x.size else 0.0
        return np.array([centre - q / 2, centre + q / 2])
    q75, q25 = np.percentile(x, [75, 25])
    width = 2 * (q75 - q25) / np.cbrt(x.size) or np.ptp(x) / 20
    width = max(width, np.ptp(x) / max_bins)
    if quantum > 0:
        width = max(1, round(width / quantum)) * quantum
        lo = (np.floor(x.min() / quantum) - 0.5) * quantum
    else:
        lo = float(x.min())
    n = int(np.ceil((x.max() - lo) / width)) + 1
    return lo + width * np.arange(n + 1)
