"""The paper's laws beside the delay-aware comparator (leader-relay): delay x loss sweeps, one figure and table.

    for spec in "paper-first-order first-order" "paper-first-order leader-relay" \\
                "paper-second-order second-order" "paper-second-order leader-relay-second-order"; do
      set -- $spec
      lftrack sweep $1 --algorithm $2 --rate 100 --delay 0,0.01,0.05,0.1,0.2 --loss 0,0.3 --jobs 2 --out sweeps/$2
    done
    python bench/sweep_comparison.py sweeps docs/img/sweep-paper-vs-relay.png

Prints a markdown table (tail error per cell) and draws the four heat maps with one log colour scale.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

PANELS = (("first-order", "paper, first order"), ("leader-relay", "leader-relay, first order"),
          ("second-order", "paper, second order"), ("leader-relay-second-order", "leader-relay, second order"))


def main(folder: Path, figure: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import LogNorm
    from matplotlib.figure import Figure

    sweeps = {name: json.loads((folder / name / "sweep.json").read_text()) for name, _ in PANELS}
    delays, losses = sweeps["first-order"]["delays"], sweeps["first-order"]["losses"]
    print("| delay | loss | " + " | ".join(title for _, title in PANELS) + " |")
    print("|---|---|" + "---|" * len(PANELS))
    grids = {}
    for name, _ in PANELS:
        cells = {(c["delay"], c["loss"]): c["tail_error"] for c in sweeps[name]["cells"]}
        grids[name] = np.array([[cells[(d, p)] for p in losses] for d in delays])
    for i, d in enumerate(delays):
        for j, p in enumerate(losses):
            print(f"| {d * 1000:g} ms | {p:g} | " + " | ".join(f"{grids[n][i, j]:.3g}" for n, _ in PANELS) + " |")
    fig = Figure(figsize=(11, 7.5), layout="constrained")
    FigureCanvasAgg(fig)
    norm = LogNorm(1e-4, 10)
    for ax, (name, title) in zip(fig.subplots(2, 2).ravel(), PANELS, strict=True):
        image = ax.imshow(np.maximum(grids[name], 1e-4), norm=norm, cmap="viridis", aspect="auto")
        for (i, j), v in np.ndenumerate(grids[name]):
            ax.text(j, i, f"{v:.3g}", ha="center", va="center", color="white" if v < 0.3 else "black", fontsize=9)
        ax.set_xticks(range(len(losses)), [f"{p:g}" for p in losses])
        ax.set_yticks(range(len(delays)), [f"{d * 1000:g}" for d in delays])
        ax.set_xlabel("loss probability per link")
        ax.set_ylabel("delay per link [ms]")
        ax.set_title(title)
    fig.colorbar(image, ax=fig.axes, label="max |x_i - x0| over the last 20 s (virtual time, 100 Hz, 60 s)")
    fig.savefig(figure, dpi=100)
    print(f"wrote {figure}")


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
