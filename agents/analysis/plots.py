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

from ._common import atomic_open, follower_array, follower_ids, leader_array, time_array
from .metrics import error_signals

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "DPI",
    "FIRST_ORDER_PANELS",
    "SECOND_ORDER_PANELS",
    "plot_first_order",
    "plot_run",
    "plot_second_order",
]

DPI = 110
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


def _new_figure(figsize: tuple[float, float]) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=DPI)
    return path


def _stride(t: np.ndarray, max_points: int) -> np.ndarray:
    """Sample indices (at most ~``max_points``, always including the last) to keep plots fast."""
    step = max(1, math.ceil(t.size / max_points))
    idx = np.arange(0, t.size, step)
    return idx if idx[-1] == t.size - 1 else np.append(idx, t.size - 1)


def _describe(meta: Mapping[str, Any]) -> str:
    dt = meta.get("dt")
    parts = [str(meta.get("algorithm", "?")), f"dt={dt:g}" if isinstance(dt, (int, float)) else "dt=?"]
    parts.append(str(meta.get("method", "?")))
    dim = int(meta.get("dim", 1) or 1)
    if dim > 1:
        parts.append(f"component 0 of dim={dim}")
    return ", ".join(parts)


def _draw_panel(
    ax: Axes,
    panel: _Panel,
    ts: Mapping[str, np.ndarray],
    meta: Mapping[str, Any],
    ideal: Mapping[str, np.ndarray] | None,
    max_points: int,
) -> None:
    t = time_array(ts)
    idx = _stride(t, max_points)
    y = follower_array(ts, panel.key)[idx, :, 0]
    if panel.ref and panel.ref in ts:  # drawn first (underneath): converged followers stay visible
        ref = leader_array(ts, panel.ref)[idx, 0]
        ax.plot(t[idx], ref, color="black", lw=2.6, label=f"leader {_SYMBOL.get(panel.ref, panel.ref)}")
    own = follower_array(ts, panel.own)[idx, :, 0] if panel.own and panel.own in ts else None
    for i, fid in enumerate(follower_ids(meta, y.shape[1])):
        ax.plot(t[idx], y[:, i], color=f"C{i % 10}", lw=1.2, label=fid)
        if own is not None:
            ax.plot(t[idx], own[:, i], color=f"C{i % 10}", lw=0.9, ls="--")
    if ideal is not None and panel.key in ideal:
        ti = time_array(ideal)
        ii = _stride(ti, max_points)
        yi = follower_array(ideal, panel.key)[ii, :, 0]
        for i in range(yi.shape[1]):
            ax.plot(ti[ii], yi[:, i], color="0.4", ls="--", lw=0.8, label="ideal run" if i == 0 else None)
    ax.set_title(f"({panel.letter}) {panel.title}", fontsize=10)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(panel.ylabel)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="best", framealpha=0.8)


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
        rows = math.ceil(len(have) / 2)
        fig = _new_figure((11.0, 3.4 * rows + 0.6))
        axes = fig.subplots(rows, 2, squeeze=False).ravel()
        for ax, panel in zip(axes, have, strict=False):
            _draw_panel(ax, panel, ts, meta, ideal, max_points)
        for ax in axes[len(have) :]:
            ax.set_visible(False)
        fig.suptitle(f"Figure {number} (order {meta.get('order', '?')}): {_describe(meta)}", fontsize=12)
        written.append(_save(fig, out / f"figure{number}.png"))
    for panel in have:
        fig = _new_figure((6.4, 4.4))
        ax = fig.subplots()
        _draw_panel(ax, panel, ts, meta, ideal, max_points)
        ax.set_title(f"({panel.letter}) {panel.title}\n{_describe(meta)}", fontsize=10)
        written.append(_save(fig, out / f"figure{number}{panel.letter}_{panel.slug}.png"))
    if "d" in ts:
        written.append(_plot_gain(ts, meta, out, max_points))
    errors = _plot_errors(ts, meta, out, ideal, max_points)
    if errors is not None:
        written.append(errors)
    return written


def _plot_gain(ts: Mapping[str, np.ndarray], meta: Mapping[str, Any], out: Path, max_points: int) -> Path:
    t = time_array(ts)
    idx = _stride(t, max_points)
    d = follower_array(ts, "d")[idx, :, 0]
    fig = _new_figure((6.4, 4.4))
    ax = fig.subplots()
    for i, fid in enumerate(follower_ids(meta, d.shape[1])):
        ax.plot(t[idx], d[:, i], color=f"C{i % 10}", lw=1.2, label=fid)
    ax.set_title(f"adaptive gain $d_i$ (adaptive-gain)\n{_describe(meta)}", fontsize=10)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("$d_i$")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    return _save(fig, out / "adaptive_gain.png")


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
    idx = _stride(t, max_points)
    ideal_errs: dict[str, np.ndarray] = {}
    if ideal is not None:
        ideal_errs = error_signals(ideal, meta.get("estimates"))
        ti = time_array(ideal)
        ii = _stride(ti, max_points)
    fig = _new_figure((9.0, 2.3 * len(errs) + 0.8))
    axes = fig.subplots(len(errs), 1, squeeze=False, sharex=True).ravel()
    for ax, (name, err) in zip(axes, errs.items(), strict=True):
        if name in ideal_errs:
            ax.plot(ti[ii], np.clip(ideal_errs[name][ii], _ERROR_FLOOR, None), color="0.55", ls="--", lw=0.8)
        for i, fid in enumerate(follower_ids(meta, err.shape[1])):
            ax.plot(t[idx], np.clip(err[idx, i], _ERROR_FLOOR, None), color=f"C{i % 10}", lw=1.0, label=fid)
        for th in _THRESHOLDS:
            ax.axhline(th, color="black", lw=0.6, ls=":")
        ax.set_yscale("log")
        ax.set_ylim(bottom=_log_bottom(err))
        ax.yaxis.set_major_locator(LogLocator(numticks=7))
        ax.yaxis.set_minor_locator(NullLocator())  # minor log ticks dominate drawing time
        ax.set_ylabel(name.replace("_", " "), fontsize=9)
        ax.grid(True, which="major", alpha=0.3)
    axes[0].legend(fontsize=7, ncol=min(6, next(iter(errs.values())).shape[1]))
    axes[-1].set_xlabel("t [s]")
    note = "; dashed grey: ideal run" if ideal_errs else ""
    head = f"error norms, floored at {_ERROR_FLOOR:g} (dotted: 0.2, 0.05, 0.01{note})"
    fig.suptitle(f"{head}\n{_describe(meta)}", fontsize=11)
    return _save(fig, out / "errors.png")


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
