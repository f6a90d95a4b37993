"""Figures beyond the paper's: the steady window (``tail.png``) and the paths in the plane (``paths_xy.png``).

``tail.png`` shows every error norm over the steady window of :func:`~lftrack.agents.analysis.health.steady_window`
(the last 20 s, at most the second half of the run), on a linear scale: the start-up transient of a short run is
never part of it. ``paths_xy.png`` (dim >= 2) draws components 0 and 1 of every position against each other.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ._common import follower_array, follower_ids, leader_array, time_array
from ._draw import FEW, band, describe, draw_followers, follower_colours, legend, new_figure, save, shade_faults, stride
from .health import steady_window
from .metrics import error_signals

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["plot_paths", "plot_tail", "tail_figure"]


def plot_tail(ts: Mapping[str, np.ndarray], meta: Mapping[str, Any], out: Path,
              ideal: Mapping[str, np.ndarray] | None = None, *, max_points: int = 20_000) -> Path | None:
    """``tail.png``: the error norms over the steady window, linear scale, ideal run dashed; ``None`` without data."""
    fig = tail_figure(ts, meta, ideal, max_points=max_points)
    return None if fig is None else save(fig, out / "tail.png")


def tail_figure(ts: Mapping[str, np.ndarray], meta: Mapping[str, Any], ideal: Mapping[str, np.ndarray] | None = None,
                *, max_points: int = 20_000) -> Figure | None:
    """The figure of :func:`plot_tail` (one axes per error norm, x limited to the steady window), not saved."""
    t = time_array(ts)
    window = steady_window(t)
    errs = {k: e for k, e in error_signals(ts, meta.get("estimates")).items() if np.isfinite(e).any()}
    if window <= 0 or not errs:
        return None
    start = float(t[-1]) - window
    keep = np.flatnonzero(t >= start)
    idx = keep[stride(t[keep], max_points)]
    ideal_errs = error_signals(ideal, meta.get("estimates")) if ideal is not None else {}
    ti = time_array(ideal) if ideal is not None else None
    fig = new_figure((9.0, 2.2 * len(errs) + 0.9))
    axes = fig.subplots(len(errs), 1, squeeze=False, sharex=True).ravel()
    n = next(iter(errs.values())).shape[1]
    for ax, (name, err) in zip(axes, errs.items(), strict=True):
        if name in ideal_errs and ti is not None:
            mine = ti >= start
            ie = ideal_errs[name][mine]
            ax.plot(ti[mine], ie if n <= FEW else band(ie)[1], color="0.55", ls="--", lw=0.8)
        draw_followers(ax, t[idx], err[idx], follower_ids(meta, n), lw=1.0)
        shade_faults(ax, meta.get("faults"), t_min=start, t_max=float(t[-1]), label=ax is axes[0])
        ax.set_ylim(bottom=0.0)
        ax.set_xlim(start, float(t[-1]))
        ax.set_ylabel(name.replace("_", " "), fontsize=9)
        ax.grid(True, alpha=0.3)
    legend(axes[0], n)
    axes[-1].set_xlabel("t [s]")
    span = float(t[-1] - t[0])
    note = "; dashed grey: ideal run" + (" (median)" if n > FEW else "") if ideal_errs else ""
    fig.suptitle(f"steady window: the last {window:g} s of {span:g} s (at most 20 s and half the run{note})\n"
                 f"{describe(meta)}", fontsize=11)
    return fig


def plot_paths(ts: Mapping[str, np.ndarray], meta: Mapping[str, Any], out: Path,
               ideal: Mapping[str, np.ndarray] | None = None, *, max_points: int = 20_000) -> Path | None:
    """``paths_xy.png`` for dim >= 2: followers' positions in the plane (o: start, square: end), the leader black."""
    if "x" not in ts or "x0" not in ts:
        return None
    x = follower_array(ts, "x")
    dim = x.shape[2]
    if dim < 2:
        return None
    t = time_array(ts)
    idx = stride(t, max_points)
    x0 = leader_array(ts, "x0")[idx]
    x = x[idx]
    n = x.shape[1]
    ids = follower_ids(meta, n)
    colours = follower_colours(n)
    fig = new_figure((7.4, 6.6))
    ax = fig.subplots()
    ax.plot(x0[:, 0], x0[:, 1], color="black", lw=2.6, label="leader $x_0$", zorder=3)
    if ideal is not None and "x" in ideal and n <= FEW:
        xi = follower_array(ideal, "x")[stride(time_array(ideal), max_points)]
        for i in range(n):
            ax.plot(xi[:, i, 0], xi[:, i, 1], color="0.4", ls="--", lw=0.8, label="ideal run" if i == 0 else None)
    many = n > FEW
    for i, fid in enumerate(ids):
        ax.plot(x[:, i, 0], x[:, i, 1], color=colours[i], lw=0.7 if many else 1.2,
                alpha=max(0.25, min(0.7, 8.0 / n)) if many else 1.0, label=None if many else fid)
    first, last = _ends(x)
    for where, marker, name in ((first, "o", "start"), (last, "s", "end")):
        ax.scatter(where[:, 0], where[:, 1], c=colours, marker=marker, s=18 if many else 30, edgecolors="black",
                   linewidths=0.4, zorder=4)
        ax.plot([], [], ls="none", marker=marker, markerfacecolor="0.7", markeredgecolor="black", label=name)
    ax.plot(*x0[0, :2], marker="o", color="black", ms=7, zorder=5)
    ax.plot(*x0[-1, :2], marker="s", color="black", ms=7, zorder=5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("position, component 0")
    ax.set_ylabel("position, component 1")
    ax.grid(True, alpha=0.3)
    legend(ax, n)
    which = "" if dim == 2 else f" (components 0 and 1 of {dim})"
    extra = f"; colour: follower index, {n} followers" if many else ""
    ax.set_title(f"paths in the plane{which}{extra}\n{describe(meta)}", fontsize=10)
    return save(fig, out / "paths_xy.png")


def _ends(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First and last finite ``(x, y)`` of every follower, ``(N, 2)`` each (NaN for one without data)."""
    first, last = np.full((x.shape[1], 2), np.nan), np.full((x.shape[1], 2), np.nan)
    for i in range(x.shape[1]):
        ok = np.flatnonzero(np.all(np.isfinite(x[:, i, :2]), axis=1))
        if ok.size:
            first[i], last[i] = x[ok[0], i, :2], x[ok[-1], i, :2]
    return first, last
