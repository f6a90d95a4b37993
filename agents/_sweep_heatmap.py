"""The heat maps of a sweep folder: one panel per variant (side by side, one colour scale), each cell annotated
with its mean over seeds and its 95 % interval; diverged cells hatched, cells with health warnings marked."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lftrack.agents.analysis._draw import new_figure, save

if TYPE_CHECKING:
    from lftrack.agents.sweep import SweepTable

__all__ = ["draw_heatmaps"]


def _text(cell: dict[str, Any], metric: str) -> str:
    value, lo, hi = cell.get(metric), cell.get(f"{metric}_lo"), cell.get(f"{metric}_hi")
    if value is None:
        return "n/a"
    return f"{value:.3g}" if lo is None else f"{value:.3g}\n[{lo:.3g}, {hi:.3g}]"


def draw_heatmaps(table: SweepTable, metric: str, path: Path, *, title: str) -> Path:
    """``metric`` over delay (rows) × loss (columns), one panel per variant of ``table``."""
    from matplotlib.patches import Rectangle

    variants = table.variants
    grids = [table.grid(metric, v) for v in variants]
    finite = np.concatenate([g[np.isfinite(g)] for g in grids])
    low, high = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    nd, nl = len(table.delays), len(table.losses)
    fig = new_figure((len(variants) * (1.35 * nl + 1.2) + 1.5, 0.85 * nd + 2.0))
    axes = fig.subplots(1, len(variants), squeeze=False)[0]
    image = None
    marked = False
    for ax, label, values in zip(axes, variants, grids, strict=True):
        ax.set_facecolor("0.8")
        image = ax.imshow(np.ma.masked_invalid(values), cmap="viridis", aspect="auto", origin="lower", vmin=low,
                          vmax=high if high > low else low + 1.0)
        for i, d in enumerate(table.delays):
            for j, p in enumerate(table.losses):
                cell = table.cell(d, p, label)
                if cell["diverged"]:
                    ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, facecolor="0.8", hatch="//", edgecolor="0.4"))
                    ax.text(j, i, f"diverged\n{cell['diverged']} of {cell['seeds']}", ha="center", va="center",
                            fontsize=7)
                elif np.isfinite(values[i, j]):
                    dark = high > low and (values[i, j] - low) / (high - low) < 0.5  # viridis is dark at the bottom
                    ax.text(j, i, _text(cell, metric), ha="center", va="center", fontsize=7,
                            color="white" if dark else "black")
                if cell["warnings"]:
                    marked = True
                    ax.plot(j + 0.36, i + 0.3, marker="^", color="red", markeredgecolor="white", ms=7, ls="none")
        ax.set_xticks(range(nl), [f"{p:g}" for p in table.losses])
        ax.set_yticks(range(nd), [f"{d:g}" for d in table.delays])
        ax.set_xlabel("loss probability (Bernoulli, every link)")
        ax.set_ylabel("delay, s (constant, every link)")
        if label:
            ax.set_title(label, fontsize=8)
    if image is not None:
        fig.colorbar(image, ax=list(axes))
    seeds = max((c["seeds"] for c in table.cells), default=1)
    note = f"mean over {seeds} seeds" + (" [95% t interval]" if seeds > 1 else "")
    fig.suptitle(f"{title}\n{note}" + (" (red triangle: health warnings, see report.md)" if marked else ""),
                 fontsize=9)
    return save(fig, path)
