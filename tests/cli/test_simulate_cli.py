"""``lftrack simulate`` end to end, as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np


def lftrack(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "lftrack", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=240)


def test_simulate_writes_the_run_directory(tmp_path: Path) -> None:
    out = tmp_path / "run"
    res = lftrack("simulate", "paper-second-order", "--out", str(out), "--duration", "8", "--dt", "0.005",
                  "--method", "euler", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "tracking" in res.stdout and str(out) in res.stdout
    for name in ("timeseries.npz", "timeseries.csv", "metrics.json", "report.md", "figure4.png", "status.json"):
        assert (out / name).stat().st_size > 0, name
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["tracking"]["settling_time"]) == {"0.2", "0.05", "0.01"}
    assert len(metrics["d"]["final"]) == 5
    assert json.loads((out / "status.json").read_text())["state"] == "complete"
    with np.load(out / "timeseries.npz") as npz:
        assert next(iter(npz.files)) == "t" and npz["t"][-1] == 8.0
        assert npz["x"].shape == (len(npz["t"]), 5, 1)


def test_bad_scenario_exits_2_without_traceback(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('algorithm = "first-order"\n[graph]\nfollowers = 2\nedges = [[1, 2]]\nleader_weights = [0, 0]\n')
    res = lftrack("simulate", str(bad), cwd=tmp_path)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr and "bad.toml" in res.stderr
    res = lftrack("simulate", "no-such-scenario", cwd=tmp_path)
    assert res.returncode == 2 and "paper-first-order" in res.stderr
