"""``lftrack.agents.sweep``: the delay x loss grid, marked divergence, the files and the heat maps."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.sweep import sweep

pytestmark = pytest.mark.timeout(180)


def test_a_small_grid_in_two_processes_marks_the_diverging_cell(tmp_path: Path) -> None:
    """The consensus baseline at k1 = 80 is unstable at a 10 ms tick (Euler: k1 dt lambda_max > 2): without delay
    x overflows to inf within 12 s; with 20 ms it is still finite (~1e194) but has left the doubles for |x_i - x0|^2
    too. Every cell is marked diverged (and drawn hatched), none crashes the sweep."""
    base = scenarios.load("baseline-first-order")
    sc = dataclasses.replace(base, params=dataclasses.replace(base.params, k1=80.0),
                             runtime=dataclasses.replace(base.runtime, rate_hz=100.0))
    table = sweep(sc, [0.0, 0.02], [0.0, 0.3], seeds=1, jobs=2, out=tmp_path, duration=12.0)
    diverged = {(c["delay"], c["loss"]): c["diverged"] for c in table.cells}
    assert set(diverged.values()) == {1}
    assert np.all(np.isnan(table.grid("tail_error")))
    with (tmp_path / "sweep.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4 and {r["status"] for r in rows} == {"diverged (non-finite values)"}
    assert table.ideal["diverged"] and table.ideal["tail_error"] is None  # the ideal graph, same tick, too
    summary = json.loads((tmp_path / "sweep.json").read_text())
    assert summary["delays"] == [0.0, 0.02] and len(summary["cells"]) == 4 and summary["ideal"]["dt"] == 0.01
    for name in ("tail_error", "ratio_to_ideal", "d_growth"):
        assert (tmp_path / f"heatmap_{name}.png").stat().st_size > 5000


def test_seeds_are_averaged_and_loss_is_measured(tmp_path: Path) -> None:
    sc = scenarios.load("simplified-first-order")
    table = sweep(sc, [0.02], [0.4], seeds=2, out=tmp_path, duration=8.0)
    assert [(r["loss"], r["seed"]) for r in table.runs] == [(0.4, 0), (0.4, 1)]
    assert table.runs[0]["tail_error"] != table.runs[1]["tail_error"]  # the seeds drew different losses
    (cell,) = table.cells
    assert cell["seeds"] == 2 and abs(cell["loss_measured"] - 0.4) < 0.03
    assert cell["tail_error"] == pytest.approx(np.mean([r["tail_error"] for r in table.runs]))
    assert cell["ratio_to_ideal"] == pytest.approx(cell["tail_error"] / table.ideal["tail_error"])
    assert cell["d_growth"] is None  # the simplified observer has no adaptive gain


def test_bad_grids_are_refused(tmp_path: Path) -> None:
    sc = scenarios.load("paper-first-order")
    with pytest.raises(ValueError, match="probability"):
        sweep(sc, [0.0], [1.5], out=tmp_path)
    with pytest.raises(ValueError, match="delay"):
        sweep(sc, [-0.1], [0.0], out=tmp_path)


def test_the_sweep_folder_has_a_report_and_marks_the_cells_with_warnings(tmp_path: Path) -> None:
    """Half a second of delay on every link (20 s runs): the paper's law tracks worse than the consensus baseline on
    the ideal graph (steady max 2.26 vs 1.93 over the last 10 s); without delay it does not."""
    sc = scenarios.load("paper-first-order")
    table = sweep(sc, [0.0, 0.5], [0.0], out=tmp_path, duration=20.0)
    cells = {c["delay"]: c for c in table.cells}
    assert "worse_than_baseline" in cells[0.5]["warning_codes"] and cells[0.5]["warnings"] == 1
    assert "worse_than_baseline" not in cells[0.0]["warning_codes"]
    with (tmp_path / "sweep.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["warnings"] for r in rows] == [r["warnings"] for r in table.runs]
    summary = json.loads((tmp_path / "sweep.json").read_text())
    assert summary["baseline"]["algorithm"] == "consensus-first-order" and summary["cells"][1]["warnings"] == 1
    report = (tmp_path / "report.md").read_text()
    sections = [line[3:] for line in report.splitlines() if line.startswith("## ")]
    assert sections[:3] == ["Health", "Grid", "Parameters"] and sections[-1].startswith("Worst cells")
    assert "- **worse_than_baseline** in 1 cell (e.g. delay 0.5 s" in report
    assert "| 0.5 s | 3 ! |" in report  # the grid, marked (a 20 s run is its own tail window)
    for name in ("heatmap_tail_error.png", "heatmap_ratio_to_ideal.png", "heatmap_d_growth.png"):
        assert f"]({name})" in report
    assert "## Worst cells (2 of 2)" in report and "| 0.5 | 0 | 3 | " in report
    assert "`k1` | `1.0` | assumed" in report
