"""summary_table and report.md."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lftrack.agents.analysis import compute_metrics, summary_table, write_report

from .synthetic import RunFactory


def test_summary_table(run_factory: RunFactory) -> None:
    ts, meta = run_factory(order=1, n=2, steps=101, duration=10.0)
    ts["u0_hat"][-1] = 10.0  # never settles
    table = summary_table(compute_metrics(ts, meta, tail=5.0))
    lines = table.splitlines()
    assert "t_s(0.2)" in lines[0] and "t_s(0.01)" in lines[0] and "tail max(5s)" in lines[0]
    u0_row = next(line for line in lines if line.startswith("u0_estimation"))
    assert u0_row.split()[1:4] == ["never"] * 3
    tracking = next(line for line in lines if line.startswith("tracking")).split()
    assert abs(float(tracking[1]) - np.log(2 / 0.2)) <= 0.1 + 1e-9
    assert any(line.startswith("f2") for line in lines)
    widths = {len(line) for line in lines[: lines.index("")] if line}
    assert len(widths) == 1  # fixed width


def test_summary_table_nan_and_baseline(run_factory: RunFactory) -> None:
    ts, meta = run_factory(order=2, hats=False, gain=False)
    ts["x"][:] = np.nan
    table = summary_table(compute_metrics(ts, meta))
    assert "n/a" in table and "adaptive gain" not in table


def test_write_report(run_factory: RunFactory, tmp_path: Path) -> None:
    ts, meta = run_factory(order=1, steps=60)
    meta["params"]["d0"] = 0.0
    meta["assumed"] |= {"d0": "d_i(0) = 0", "observers": "hats start at 0"}
    metrics = compute_metrics(ts, meta)
    for name in ("figure3.png", "figure3b_u0_estimation.png", "errors.png"):
        (tmp_path / name).write_bytes(b"png")  # links are made for the PNGs present
    path = write_report(tmp_path, metrics, meta, extra_sections={"Deviation from ideal": "max 0.0"})
    text = path.read_text(encoding="utf-8")
    assert path == tmp_path / "report.md"
    assert "| `k1` | `2.0` | assumed (the paper leaves it open): not stated in Section 5 |" in text
    assert "| `c` | `0.5` | scenario |" in text
    assert "| `d0` | `0.0` | assumed (the paper leaves it open): d_i(0) = 0 |" in text
    assert "| `observers` | `hats start at 0` | assumed (the paper leaves it open) |" in text
    assert "![figure3](figure3.png)" in text and "(figure3b_u0_estimation.png)" in text
    assert "![errors](errors.png)" in text and "adaptive_gain" not in text
    assert summary_table(metrics) in text
    assert text.index("## Figures") < text.index("## Deviation from ideal") and "max 0.0" in text
