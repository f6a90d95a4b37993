"""Plotting writes readable PNGs without a display and without importing matplotlib eagerly."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lftrack.agents.analysis import plot_first_order, plot_run, plot_second_order

from .synthetic import RunFactory

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _check_pngs(paths: list[Path], expected: set[str]) -> None:
    assert {p.name for p in paths} == expected
    for p in paths:
        data = p.read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 5_000, p.name


def test_first_order_figure3(run_factory: RunFactory, tmp_path: Path) -> None:
    ts, meta = run_factory(order=1, steps=120)
    paths = plot_first_order(ts, meta, tmp_path / "fig")
    _check_pngs(
        paths,
        {
            "figure3.png",
            "figure3a_position.png",
            "figure3b_u0_estimation.png",
            "figure3c_x0_estimation.png",
            "figure3d_input.png",
            "adaptive_gain.png",
            "errors.png",
        },
    )


def test_second_order_figure4_with_ideal_nan_and_nonuniform_time(
    run_factory: RunFactory, tmp_path: Path
) -> None:
    ideal, meta = run_factory(order=2, steps=120)
    ts = {k: v[::3].copy() for k, v in ideal.items()}
    ts["t"] = ts["t"] + np.linspace(0.0, 0.01, ts["t"].size) ** 2  # jittered, still increasing
    ts["v0_hat"][:5] = np.nan
    ts["u0_hat"][:, 0] = np.nan  # one agent never reported
    paths = plot_second_order(ts, meta, tmp_path, ideal=ideal)
    letters = {
        "a_position",
        "b_velocity",
        "c_v0_estimation",
        "d_v_estimation",
        "e_u0_estimation",
        "f_x0_estimation",
        "g_input",
    }
    _check_pngs(
        paths, {"figure4.png", "adaptive_gain.png", "errors.png"} | {f"figure4{x}.png" for x in letters}
    )


@pytest.mark.parametrize("order", [1, 2])
def test_baseline_plots_only_its_panels(run_factory: RunFactory, tmp_path: Path, order: int) -> None:
    ts, meta = run_factory(order=order, steps=80, hats=False, gain=False, dim=2)
    paths = plot_run(ts, meta, tmp_path)
    n = order + 2
    expected = {f"figure{n}.png", f"figure{n}a_position.png", "errors.png"}
    expected |= {"figure3d_input.png"} if order == 1 else {"figure4b_velocity.png", "figure4g_input.png"}
    _check_pngs(paths, expected)


def test_plot_run_rejects_unknown_order(run_factory: RunFactory, tmp_path: Path) -> None:
    ts, meta = run_factory()
    meta["order"] = 3
    with pytest.raises(ValueError, match="order"):
        plot_run(ts, meta, tmp_path)


def test_importing_analysis_does_not_import_matplotlib() -> None:
    code = "import sys, lftrack.agents.analysis; sys.exit('matplotlib' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False, timeout=60).returncode == 0
