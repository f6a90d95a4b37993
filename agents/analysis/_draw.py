"""Drawing helpers shared by every figure: Agg figures, follower lines that work for 2 or 200 followers, fault shading.

Followers: up to :data:`FEW` of them get one labelled colour each (``C0..C9``). Beyond that each follower is a thin
line coloured by its index (viridis), under a grey min–max band and the median in red; the legend then lists
only the leader, the band, the median, the ideal run and the faults.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ._common import atomic_open

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["DPI", "FEW", "MANY_POINTS", "band", "describe", "draw_followers", "draw_ideal", "follower_colours",
           "legend", "new_figure", "quiet_corner", "save", "shade_faults", "stride"]

DPI = 110
FEW = 10
"""Up to this many followers are drawn one labelled colour each."""
MANY_POINTS = 1500
"""Samples per follower line beyond :data:`FEW` followers (their band and median use every sample)."""

PARTITION_COLOUR, CRASH_COLOUR, RESTART_COLOUR = "tab:orange", "tab:red", "tab:green"


def new_figure(figsize: tuple[float, float]) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save(fig: Figure, path: Path) -> Path:
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=DPI)
    return path


def stride(t: np.ndarray, max_points: int) -> np.ndarray:
    """Sample indices (at most ~``max_points``, always including the last) to keep plots fast."""
    step = max(1, math.ceil(t.size / max_points))
    idx = np.arange(0, t.size, step)
    return idx if idx[-1] == t.size - 1 else np.append(idx, t.size - 1)


def describe(meta: Mapping[str, Any]) -> str:
    dt = meta.get("dt")
    parts = [str(meta.get("algorithm", "?")), f"dt={dt:g}" if isinstance(dt, (int, float)) else "dt=?"]
    parts.append(str(meta.get("method", "?")))
    n = len(meta.get("followers") or [])
    if n > FEW:
        parts.append(f"{n} followers")
    dim = int(meta.get("dim", 1) or 1)
    if dim > 1:
        parts.append(f"dim={dim}")
    return ", ".join(parts)


def follower_colours(n: int) -> list[Any]:
    if n <= FEW:
        return [f"C{i % 10}" for i in range(n)]
    from matplotlib import colormaps

    cmap = colormaps["viridis"]
    return [cmap(i / max(n - 1, 1)) for i in range(n)]


def band(y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per row: min, median, max over the finite columns (NaN where a row has none), without warnings."""
    finite = np.isfinite(y)
    some = finite.any(axis=1)
    lo = np.where(some, np.min(np.where(finite, y, np.inf), axis=1), np.nan)
    hi = np.where(some, np.max(np.where(finite, y, -np.inf), axis=1), np.nan)
    med = np.full(y.shape[0], np.nan)
    if some.any():
        rows = np.where(finite[some], y[some], np.nan)  # +-inf counts as no data here
        med[some] = np.median(rows, axis=1) if finite[some].all() else np.nanmedian(rows, axis=1)
    return lo, med, hi


def draw_followers(ax: Axes, t: np.ndarray, y: np.ndarray, ids: Sequence[str], *, own: np.ndarray | None = None,
                   lw: float = 1.2) -> None:
    """One line per follower (``y`` is ``(T, N)``); ``own`` (same shape) dashed in the same colour.

    Beyond :data:`FEW` followers: thin index-coloured lines (one collection, at most :data:`MANY_POINTS` samples
    each), under the grey min–max band and the red median (every sample).
    """
    n = y.shape[1]
    colours = follower_colours(n)
    if n <= FEW:
        for i, fid in enumerate(ids):
            ax.plot(t, y[:, i], color=colours[i], lw=lw, label=fid)
            if own is not None:
                ax.plot(t, own[:, i], color=colours[i], lw=0.9, ls="--")
        return
    from matplotlib.collections import LineCollection

    idx = stride(t, MANY_POINTS)
    segments = np.stack([np.broadcast_to(t[idx, None], (idx.size, n)), y[idx]], axis=2).transpose(1, 0, 2)
    ax.add_collection(LineCollection(list(segments), colors=colours, linewidths=0.6,
                                     alpha=max(0.15, min(0.6, 8.0 / n)), zorder=2))
    lo, med, hi = band(y)
    ax.fill_between(t, lo, hi, color="0.5", alpha=0.25, lw=0, label=f"followers min–max ({n})", zorder=1)
    ax.plot(t, med, color="tab:red", lw=1.5, label="followers median", zorder=3)
    if own is not None:
        ax.plot(t, band(own)[1], color="tab:red", lw=1.0, ls="--", label="median (dashed signal)", zorder=3)
    ax.autoscale_view()


def draw_ideal(ax: Axes, t: np.ndarray, y: np.ndarray, *, label: str = "ideal run") -> None:
    """The ideal run, thin dashed grey: every follower when few, else its median."""
    if y.shape[1] <= FEW:
        for i in range(y.shape[1]):
            ax.plot(t, y[:, i], color="0.4", ls="--", lw=0.8, label=label if i == 0 else None)
    else:
        ax.plot(t, band(y)[1], color="0.3", ls="--", lw=1.0, label=f"{label} (median)")


def shade_faults(ax: Axes, faults: Mapping[str, Any] | None, *, t_min: float | None = None,
                 t_max: float | None = None, label: bool = True) -> None:
    """Partitions (orange) and crash/outage windows (red), with a red line at each crash, green at each restart."""
    if not faults:
        return
    labelled: set[str] = set()

    def once(name: str) -> str | None:
        if not label or name in labelled:
            return None
        labelled.add(name)
        return name

    def clip(a: float, b: float) -> tuple[float, float] | None:
        lo, hi = max(a, t_min) if t_min is not None else a, min(b, t_max) if t_max is not None else b
        return (lo, hi) if hi > lo else None

    end = t_max if t_max is not None else max((p["end"] for p in faults.get("partitions", [])), default=0.0)
    named = label and len(faults.get("partitions", [])) + len(faults.get("crashes", [])) <= 6

    def name(span: tuple[float, float], text: str, colour: str) -> None:
        if named:
            ax.text(span[0], 0.01, f" {text}", transform=ax.get_xaxis_transform(), ha="left", va="bottom",
                    fontsize=6.5, color=colour, clip_on=True)

    for p in faults.get("partitions", []):
        span = clip(p["start"], p["end"])
        if span:
            ax.axvspan(*span, color=PARTITION_COLOUR, alpha=0.15, lw=0, label=once("partition"))
            name(span, f"cut {p['label']}", "tab:brown")
    for c in faults.get("crashes", []):
        stop = c["end"] if c["end"] is not None else max(end, c["start"])
        span = clip(c["start"], stop)
        if span:
            ax.axvspan(*span, color=CRASH_COLOUR, alpha=0.10, lw=0, label=once("crash / outage"))
            name(span, f"{c['agent']} down", CRASH_COLOUR)
        if clip(c["start"], c["start"] + 1e-12):
            ax.axvline(c["start"], color=CRASH_COLOUR, lw=0.9)
        if c["end"] is not None and clip(c["end"], c["end"] + 1e-12):
            ax.axvline(c["end"], color=RESTART_COLOUR, lw=0.9, ls="--", label=once("restart"))


def legend(ax: Axes, n_followers: int, **kw: Any) -> None:
    """A legend (only the summary entries beyond :data:`FEW` followers) in the corner with the least data."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, ncol=2 if n_followers <= FEW else 1, loc=quiet_corner(ax), framealpha=0.8, **kw)


_CORNERS = {"upper right": (0.55, 0.6), "upper left": (0.0, 0.6), "lower left": (0.0, 0.0), "lower right": (0.55, 0.0)}


def quiet_corner(ax: Axes, *, samples: int = 400) -> str:
    """The corner of ``ax`` covered by the fewest line vertices (a few hundred per line): matplotlib's ``"best"``
    weighs every vertex, which is slow with long runs (and warns about it)."""
    to_axes = ax.transData + ax.transAxes.inverted()
    counts = dict.fromkeys(_CORNERS, 0)
    for line in ax.get_lines():
        xy = np.asarray(line.get_xydata(), dtype=float)
        if xy.ndim != 2 or xy.shape[0] == 0:
            continue
        xy = xy[:: max(1, xy.shape[0] // samples)]
        xy = xy[np.all(np.isfinite(xy), axis=1)]
        if xy.size == 0:
            continue
        pts = to_axes.transform(xy)
        for name, (x0, y0) in _CORNERS.items():
            counts[name] += int(np.sum((pts[:, 0] >= x0) & (pts[:, 0] <= x0 + 0.45)
                                       & (pts[:, 1] >= y0) & (pts[:, 1] <= y0 + 0.4)))
    return min(_CORNERS, key=lambda name: counts[name])  # ties: upper right first
