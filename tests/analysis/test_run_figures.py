"""Figures for any scenario: every component, x-y paths, 2 to 200 followers, the steady window, the graph, faults."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from lftrack import scenarios
from lftrack.agents.analysis._draw import draw_followers, new_figure, shade_faults
from lftrack.agents.analysis.graph_figure import hops_from_leader, layout
from lftrack.agents.analysis.run_figures import tail_figure
from lftrack.agents.simulate import simulate_to_dir

from .synthetic import RunFactory


def test_a_dim_2_scenario_with_20_followers_on_a_random_graph_gets_every_figure(tmp_path: Path) -> None:
    sc = scenarios.load("plane-random-20")  # shipped: dim 2, 20 followers, a random graph
    assert sc.dim == 2 and sc.graph.n == 20
    out = tmp_path / "run"
    simulate_to_dir(sc, out, dt=0.01, method="euler", duration=10.0)
    pngs = {p.name for p in out.glob("*.png")}
    assert pngs == {"figure3.png", "figure3a_position.png", "figure3b_u0_estimation.png", "figure3c_x0_estimation.png",
                    "figure3d_input.png", "adaptive_gain.png", "errors.png", "tail.png", "paths_xy.png", "graph.png"}
    height, width, _ = imread(out / "figure3.png").shape
    assert height > width  # one row per panel, a column per component (dim 1: two panels a row)
    panel_h, panel_w, _ = imread(out / "figure3a_position.png").shape
    assert panel_w > 1.5 * panel_h  # both components side by side
    report = (out / "report.md").read_text()
    for name in ("tail.png", "paths_xy.png", "graph.png"):
        assert f"]({name})" in report


def test_followers_are_in_the_legend_only_when_few() -> None:
    t = np.linspace(0, 1, 50)
    for n, expected in ((3, ["f1", "f2", "f3"]), (20, ["followers min–max (20)", "followers median"])):
        ax = new_figure((4, 3)).subplots()
        y = np.sin(t[:, None] + np.arange(n))
        y[:5, 0] = np.nan  # a follower without data yet: no warning, no hole in the band
        draw_followers(ax, t, y, [f"f{i + 1}" for i in range(n)])
        assert ax.get_legend_handles_labels()[1] == expected


def test_the_tail_figure_of_a_20_s_run_leaves_out_the_start_up(run_factory: RunFactory) -> None:
    ts, meta = run_factory(order=1, n=2, steps=201, duration=20.0)
    fig = tail_figure(ts, meta, ideal=ts)
    assert fig is not None
    assert all(ax.get_xlim() == (10.0, 20.0) for ax in fig.axes)
    assert "the last 10 s of 20 s" in fig.get_suptitle()


def test_fault_windows_are_shaded_and_named() -> None:
    ax = new_figure((4, 3)).subplots()
    ax.plot([0, 10], [0, 1])
    faults = {"partitions": [{"start": 2.0, "end": 4.0, "label": "leader - f1"}],
              "crashes": [{"agent": "f3", "start": 6.0, "end": 8.0, "kind": "crash"},
                          {"agent": "f4", "start": 9.0, "end": None, "kind": "crash"}]}
    shade_faults(ax, faults, t_min=0.0, t_max=10.0)
    assert len(ax.patches) == 3
    assert ax.get_legend_handles_labels()[1] == ["partition", "crash / outage", "restart"]
    assert {t.get_text().strip() for t in ax.texts} == {"cut leader - f1", "f3 down", "f4 down"}


def test_a_ring_is_drawn_in_cycle_order_and_any_graph_gets_distinct_positions() -> None:
    ring = [(0, 2, 1.0), (2, 1, 1.0), (1, 3, 1.0), (3, 4, 1.0), (4, 0, 1.0)]
    pos, leader = layout(5, ring, [1, 0, 0, 0, 0])
    assert np.allclose(np.linalg.norm(pos, axis=1), 1.0)
    for i, j, _ in ring:  # neighbours on the cycle are neighbours on the circle
        assert np.linalg.norm(pos[i] - pos[j]) == pytest.approx(2 * np.sin(np.pi / 5))
    assert np.linalg.norm(leader) == pytest.approx(1.5)
    assert hops_from_leader(5, ring, [1, 0, 0, 0, 0]) == [1, 3, 2, 3, 2]
    rng = np.random.default_rng(1)
    edges = sorted({(int(min(a, b)), int(max(a, b)), 1.0) for a, b in rng.integers(0, 60, (90, 2)) if a != b})
    pos, leader = layout(60, edges, [1.0] + [0.0] * 59)
    gaps = np.linalg.norm(pos[:, None] - pos[None], axis=2) + np.eye(60)
    assert np.all(np.isfinite(pos)) and gaps.min() > 1e-3
