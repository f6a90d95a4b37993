"""Figures 3 and 4 of the paper (Section 5), the adaptive gain and error norms, rendered with Agg.

matplotlib is imported lazily inside the functions, and figures are built on ``FigureCanvasAgg``
directly (no pyplot, no display, no global figure state), so importing this module is cheap and
plotting is safe in worker threads and headless containers.

Panels (paper letters kept even when a baseline lacks some of them):

- Figure 3, first order: (a) ``x_i`` vs ``x0``, (b) ``u0_hat_i`` vs ``u0``, (c) ``x0_hat_i`` vs ``x0``,
  (d) ``u_i`` vs ``u0``.
- Figure 4, second order: (a) ``x_i`` vs ``x0``, (b) ``v_i`` vs ``v0``, (c) ``v0_hat_i`` vs ``v0``,
  (d) ``v_hat_i`` vs ``v_i``, (e) ``u0_hat_i`` vs ``u0``, (f) ``x0_hat_i`` vs ``x0``, (g) ``u_i`` vs ``u0``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ._common import follower_array, follower_ids, leader_array, time_array
from ._draw import (
    DPI,
    FEW,
    band,
    describe,
    draw_followers,
    draw_ideal,
    legend,
    new_figure,
    quiet_corner,
    save,
    shade_faults,
    stride,
)
from .metrics import error_signals

if TYPE_CHECKING:
    from matplotlib.axes import Axes

__all__ = [
    "DPI",
    "FIRST_ORDER_PANELS",
    "SECOND_ORDER_PANELS",
    "plot_all",
    "plot_first_order",
    "plot_run",
    "plot_second_order",
]

_ERROR_FLOOR = 1e-12
_THRESHOLDS = (0.2, 0.05, 0.01)
_SYMBOL = {"x0": "$x_0$", "v0": "$v_0$", "u0": "$u_0$"}


@dataclass(frozen=True)
class _Panel:
    letter: str
    slug: str
    title: str
    key: str  # follower signal, one coloured line per follower
    ref: str | None  # leader signal drawn black and thick
    own: str | None  # follower signal drawn as the per-follower reference (thin, dashed, same colour)
    ylabel: str


FIRST_ORDER_PANELS: tuple[_Panel, ...] = (
    _Panel("a", "position", "position tracking", "x", "x0", None, r"$x_i$, $x_0$"),
    _Panel("b", "u0_estimation", "estimates of leader input", "u0_hat", "u0", None, r"$\hat u_{0,i}$, $u_0$"),
    _Panel(
        "c", "x0_estimation", "estimates of leader position", "x0_hat", "x0", None, r"$\hat x_{0,i}$, $x_0$"
    ),
    _Panel("d", "input", "inputs vs the leader's", "u", "u0", None, r"$u_i$, $u_0$"),
)
SECOND_ORDER_PANELS: tuple[_Panel, ...] = (
    _Panel("a", "position", "position tracking", "x", "x0", None, r"$x_i$, $x_0$"),
    _Panel("b", "velocity", "velocity tracking", "v", "v0", None, r"$v_i$, $v_0$"),
    _Panel(
        "c", "v0_estimation", "estimates of leader velocity", "v0_hat", "v0", None, r"$\hat v_{0,i}$, $v_0$"
    ),
    _Panel(
        "d",
        "v_estimation",
        "own velocity estimates (dashed: $v_i$)",
        "v_hat",
        None,
        "v",
        r"$\hat v_i$, $v_i$",
    ),
    _Panel("e", "u0_estimation", "estimates of leader input", "u0_hat", "u0", None, r"$\hat u_{0,i}$, $u_0$"),
    _Panel(
        "f", "x0_estimation", "estimates of leader position", "x0_hat", "x0", None, r"$\hat x_{0,i}$, $x_0$"
    ),
    _Panel("g", "input", "inputs vs the leader's", "u", "u0", None, r"$u_i$, $u_0$"),
)


_TITLES = {"x0": "leader position", "u0": "leader input", "v0": "leader velocity"}
_HAT = {"x0_hat": r"$\hat x_{0,i}$", "u0_hat": r"$\hat u_{0,i}$", "v0_hat": r"$\hat v_{0,i}$", "v_hat": r"$\hat v_i$",
        "v": "$v_i$"}


def panels_for(meta: Mapping[str, Any]) -> tuple[_Panel, ...]:
    """The panels of a run: the paper's figure, or — for an algorithm that declares its ``estimates`` in
    ``meta`` — position (and velocity), one panel per estimate, and the input, in that order."""
    order, estimates = meta.get("order"), meta.get("estimates")
    if estimates is None:
        return FIRST_ORDER_PANELS if order == 1 else SECOND_ORDER_PANELS
    panels = [FIRST_ORDER_PANELS[0], *((SECOND_ORDER_PANELS[1],) if order == 2 else ())]
    for key, ref in estimates.items():
        leader = ref in _SYMBOL
        title = (f"estimates of {_TITLES[ref]}" if ref in _TITLES
                 else f"{key} vs {ref}" + ("" if leader else " (dashed)"))
        label = f"{_HAT.get(key, key)}, {_SYMBOL.get(ref) or _HAT.get(ref, ref)}"
        panels.append(_Panel("?", f"{ref}_estimation", title, key, ref if leader else None, None if leader else ref,
                             label))
    panels.append(FIRST_ORDER_PANELS[-1])
    known = {(p.key, p.ref, p.own): p for p in (*FIRST_ORDER_PANELS, *SECOND_ORDER_PANELS)}
    return tuple(replace(known.get((p.key, p.ref, p.own), p), letter=chr(ord("a") + k))
                 for k, p in enumerate(panels))


def _component_title(panel: _Panel, k: int, dim: int) -> str:
    return f"({panel.letter}) {panel.title}" + (f", component {k}" if dim > 1 else "")


def _draw_panel(
    ax: Axes,
    panel: _Panel,
    ts: Mapping[str, np.ndarray],
    meta: Mapping[str, Any],
    ideal: Mapping[str, np.ndarray] | None,
    max_points: int,
    k: int = 0,
) -> None:
    t = time_array(ts)
    idx = stride(t, max_points)
    values = follower_array(ts, panel.key)
    dim = values.shape[2]
    y = values[idx, :, k]
    if panel.ref and panel.ref in ts:  # drawn first (underneath): converged followers stay visible
        ref = leader_array(ts, panel.ref)[idx, k]
        ax.plot(t[idx], ref, color="black", lw=2.6, label=f"leader {_SYMBOL.get(panel.ref, panel.ref)}")
    own = follower_array(ts, panel.own)[idx, :, k] if panel.own and panel.own in ts else None
    ids = follower_ids(meta, y.shape[1])
    draw_followers(ax, t[idx], y, ids, own=own)
    if ideal is not None and panel.key in ideal:
        ti = time_array(ideal)
        ii = stride(ti, max_points)
        draw_ideal(ax, ti[ii], follower_array(ideal, panel.key)[ii, :, k])
    shade_faults(ax, meta.get("faults"), t_min=float(t[0]), t_max=float(t[-1]))
    ax.set_title(_component_title(panel, k, dim), fontsize=10)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(panel.ylabel + (f" [{k}]" if dim > 1 else ""))
    ax.grid(True, alpha=0.3)
    legend(ax, len(ids))


def _plot_figure(
    number: int,
    panels: Sequence[_Panel],
    ts: Mapping[str, np.ndarray],
    meta: Mapping[str, Any],
    out_dir: str | os.PathLike[str],
    ideal: Mapping[str, np.ndarray] | None,
    max_points: int,
) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    have = [p for p in panels if p.key in ts]
    written: list[Path] = []
    if have:
        dim = follower_array(ts, have[0].key).shape[2]
        if dim == 1:
            rows, cols = math.ceil(len(have) / 2), 2
            cells = [(p, 0) for p in have]
        else:  # one row per panel, one column per component
            rows, cols = len(have), dim
            cells = [(p, k) for p in have for k in range(dim)]
        fig = new_figure((11.0 if dim == 1 else 5.2 * dim, 3.4 * rows + 0.6))
        axes = fig.subplots(rows, cols, squeeze=False).ravel()
        for ax, (panel, k) in zip(axes, cells, strict=False):
            _draw_panel(ax, panel, ts, meta, ideal, max_points, k)
        for ax in axes[len(cells) :]:
            ax.set_visible(False)
        fig.suptitle(f"Figure {number} (order {meta.get('order', '?')}): {describe(meta)}", fontsize=12)
        written.append(save(fig, out / f"figure{number}.png"))
    for panel in have:
        dim = follower_array(ts, panel.key).shape[2]
        fig = new_figure((6.4 if dim == 1 else 5.2 * dim, 4.4))
        for k, ax in enumerate(fig.subplots(1, dim, squeeze=False).ravel()):
            _draw_panel(ax, panel, ts, meta, ideal, max_points, k)
            ax.set_title(f"{_component_title(panel, k, dim)}\n{describe(meta)}", fontsize=10)
        written.append(save(fig, out / f"figure{number}{panel.letter}_{panel.slug}.png"))
    if "d" in ts:
        written.append(_plot_gain(ts, meta, out, max_points))
    errors = _plot_errors(ts, meta, out, ideal, max_points)
    if errors is not None:
        written.append(errors)
    return written


def _plot_gain(ts: Mapping[str, np.ndarray], meta: Mapping[str, Any], out: Path, max_points: int) -> Path:
    t = time_array(ts)
    idx = stride(t, max_points)
    d = follower_array(ts, "d")
    dim = d.shape[2]
    ids = follower_ids(meta, d.shape[1])
    fig = new_figure((6.4 if dim == 1 else 5.2 * dim, 4.4))
    for k, ax in enumerate(fig.subplots(1, dim, squeeze=False).ravel()):
        draw_followers(ax, t[idx], d[idx, :, k], ids)
        shade_faults(ax, meta.get("faults"), t_min=float(t[0]), t_max=float(t[-1]))
        comp = f", component {k}" if dim > 1 else ""
        ax.set_title(f"adaptive gain $d_i$ (adaptive-gain){comp}\n{describe(meta)}", fontsize=10)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("$d_i$" + (f" [{k}]" if dim > 1 else ""))
        ax.grid(True, alpha=0.3)
        legend(ax, len(ids))
    return save(fig, out / "adaptive_gain.png")


def _log_bottom(err: np.ndarray) -> float:
    """Lower y-limit: a decade under the run's 1st percentile of positive errors, within [floor, 1e-3]."""
    pos = err[np.isfinite(err) & (err > 0)]
    if pos.size == 0:
        return _ERROR_FLOOR
    lo = 10.0 ** (math.floor(math.log10(float(np.percentile(pos, 1.0)))) - 1)
    return float(min(max(lo, _ERROR_FLOOR), 1e-3))


def _plot_errors(
    ts: Mapping[str, np.ndarray],
    meta: Mapping[str, Any],
    out: Path,
    ideal: Mapping[str, np.ndarray] | None,
    max_points: int,
) -> Path | None:
    from matplotlib.ticker import LogLocator, NullLocator

    errs = {k: e for k, e in error_signals(ts, meta.get("estimates")).items() if np.isfinite(e).any()}
    if not errs:
        return None
    t = time_array(ts)
    idx = stride(t, max_points)
    ideal_errs: dict[str, np.ndarray] = {}
    if ideal is not None:
        ideal_errs = error_signals(ideal, meta.get("estimates"))
        ti = time_array(ideal)
        ii = stride(ti, max_points)
    fig = new_figure((9.0, 2.3 * len(errs) + 0.8))
    axes = fig.subplots(len(errs), 1, squeeze=False, sharex=True).ravel()
    n = next(iter(errs.values())).shape[1]
    for ax, (name, err) in zip(axes, errs.items(), strict=True):
        if name in ideal_errs:
            ie = np.clip(ideal_errs[name][ii], _ERROR_FLOOR, None)
            ax.plot(ti[ii], ie if n <= FEW else band(ie)[1], color="0.55", ls="--", lw=0.8)
        draw_followers(ax, t[idx], np.clip(err[idx], _ERROR_FLOOR, None), follower_ids(meta, err.shape[1]), lw=1.0)
        shade_faults(ax, meta.get("faults"), t_min=float(t[0]), t_max=float(t[-1]), label=ax is axes[0])
        for th in _THRESHOLDS:
            ax.axhline(th, color="black", lw=0.6, ls=":")
        ax.set_yscale("log")
        ax.set_ylim(bottom=_log_bottom(err))
        ax.yaxis.set_major_locator(LogLocator(numticks=7))
        ax.yaxis.set_minor_locator(NullLocator())  # minor log ticks dominate drawing time
        ax.set_ylabel(name.replace("_", " "), fontsize=9)
        ax.grid(True, which="major", alpha=0.3)
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=7, ncol=min(6, n) if n <= FEW else 3, loc=quiet_corner(axes[0]))
    axes[-1].set_xlabel("t [s]")
    note = "; dashed grey: ideal run" + (" (median)" if n > FEW else "") if ideal_errs else ""
    head = f"error norms, floored at {_ERROR_FLOOR:g} (dotted: 0.2, 0.05, 0.01{note})"
    fig.suptitle(f"{head}\n{describe(meta)}", fontsize=11)
    return save(fig, out / "errors.png")


def plot_first_order(
    ts: Mapping[str, np.ndarray],
    meta: Mapping[str, Any],
    out_dir: str | os.PathLike[str],
    ideal: Mapping[str, np.ndarray] | None = None,
    *,
    max_points: int = 20_000,
) -> list[Path]:
    """Write ``figure3.png``, ``figure3<letter>_<panel>.png``, ``adaptive_gain.png``, ``errors.png``.

    Only panels whose follower signal is present are drawn. ``ideal`` is overlaid as thin dashed grey
    lines. Long runs are sampled down to about ``max_points`` points per line. Returns the paths.
    """
    return _plot_figure(3, panels_for({**meta, "order": 1}), ts, meta, out_dir, ideal, max_points)


def plot_second_order(
    ts: Mapping[str, np.ndarray],
    meta: Mapping[str, Any],
    out_dir: str | os.PathLike[str],
    ideal: Mapping[str, np.ndarray] | None = None,
    *,
    max_points: int = 20_000,
) -> list[Path]:
    """Write ``figure4.png`` (panels a-g), one PNG per panel, ``adaptive_gain.png`` and ``errors.png``.

    Same conventions as :func:`plot_first_order`. Returns the paths written.
    """
    return _plot_figure(4, panels_for({**meta, "order": 2}), ts, meta, out_dir, ideal, max_points)


def plot_run(
    ts: Mapping[str, np.ndarray],
    meta: Mapping[str, Any],
    out_dir: str | os.PathLike[str],
    ideal: Mapping[str, np.ndarray] | None = None,
    *,
    max_points: int = 20_000,
) -> list[Path]:
    """Dispatch on ``meta["order"]`` (1: Figure 3, 2: Figure 4)."""
    order = meta.get("order")
    if order == 1:
        return plot_first_order(ts, meta, out_dir, ideal, max_points=max_points)
    if order == 2:
        return plot_second_order(ts, meta, out_dir, ideal, max_points=max_points)
    raise ValueError(f'meta["order"] must be 1 or 2, got {order!r}')


def plot_all(
    ts: Mapping[str, np.ndarray],
    meta: Mapping[str, Any],
    out_dir: str | os.PathLike[str],
    ideal: Mapping[str, np.ndarray] | None = None,
    *,
    max_points: int = 20_000,
) -> list[Path]:
    """Every figure of a run directory: :func:`plot_run`, then ``tail.png`` (the steady window), ``paths_xy.png``
    (dim >= 2) and ``graph.png`` (when ``meta["graph"]`` describes the graph). Returns the paths written."""
    from .graph_figure import plot_graph
    from .run_figures import plot_paths, plot_tail

    written = plot_run(ts, meta, out_dir, ideal, max_points=max_points)
    out = Path(out_dir)
    written += [p for p in (plot_tail(ts, meta, out, ideal), plot_paths(ts, meta, out, ideal, max_points=max_points))
                if p is not None]
    if meta.get("graph"):
        written.append(plot_graph(meta["graph"], out / "graph.png", title=str(meta.get("scenario") or "")))
    return written
