"""A faulted virtual run directory tells the whole story: health first, the faults injected, their windows."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

import lftrack
from lftrack.agents.analysis.timeseries_io import load_npz
from lftrack.agents.testing import health_warnings
from lftrack.scenarios import resolve

pytestmark = pytest.mark.timeout(240)

FAULTS = """
[network]
seed = 3
[network.default]
delay = {kind = "uniform", low = 0.0, high = 0.01}
loss = 0.05
[[network.partition]]
start = 3.0
end = 5.0
links = [["leader", "f1"]]
[[network.crash]]
agent = "f3"
at = 6.0
restart = 8.0
"""


@pytest.fixture(scope="module")
def faulted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``lftrack run <copy of paper-first-order with a partition and a crash> --virtual --duration 10``."""
    folder = tmp_path_factory.mktemp("faulted")
    scenario = folder / "faulted.toml"
    scenario.write_text(resolve("paper-first-order").read_text() + FAULTS)
    out = folder / "run"
    res = subprocess.run([sys.executable, "-m", "lftrack", "run", str(scenario), "--virtual", "--duration", "10",
                          "--out", str(out)], capture_output=True, text=True, timeout=200, cwd=folder)
    assert res.returncode == 0, res.stderr
    assert "health:" in res.stdout
    return out


def test_the_report_starts_with_health_and_has_a_faults_section(faulted: Path) -> None:
    text = (faulted / "report.md").read_text()
    sections = [line[3:] for line in text.splitlines() if line.startswith("## ")]
    assert sections[0] == "Health"
    assert sections.index("Faults") < sections.index("Figures")
    faults = text[text.index("## Faults"):text.index("## Figures")]
    for expected in ("every link: delay uniform(low=0, high=0.01), loss 0.05 (Bernoulli)",
                     "partition [3, 5) s: leader - f1", "crash of f3 at 6 s, restarts at 8 s (fresh state)",
                     "f3 down from 6 s to 8 s", "| offered | forwarded |", "| leader->f1 |", "partitioned 400"):
        assert expected in faults, expected
    events = [json.loads(line) for line in (faulted / "fault_events.jsonl").read_text().splitlines()]
    assert f"Events (`fault_events.jsonl`, {len(events)})" in faults


def test_status_metrics_and_report_carry_the_same_warnings(faulted: Path) -> None:
    status = json.loads((faulted / "status.json").read_text())
    health = json.loads((faulted / "metrics.json").read_text())["health"]
    assert status["state"] == "complete"
    assert status["warnings"] == [w["message"] for w in health["warnings"]]
    report = (faulted / "report.md").read_text()
    for w in health["warnings"]:
        assert f"- **{w['code']}**: {w['message']}" in report
    assert "missing_data" not in {w["code"] for w in health["warnings"]}  # f3's gap is the injected crash
    assert health["baseline"]["algorithm"] == "consensus-first-order" and health["window_s"] == 5.0
    assert set(health["timing"]) == {"leader", "f1", "f2", "f3", "f4", "f5"}


def test_the_fault_windows_are_saved_with_the_time_series_and_every_figure_is_drawn(faulted: Path) -> None:
    _, meta = load_npz(faulted / "timeseries.npz")
    assert meta["faults"]["partitions"] == [{"start": 3.0, "end": 5.0, "label": "leader - f1"}]
    assert meta["faults"]["crashes"] == [{"agent": "f3", "start": 6.0, "end": 8.0, "kind": "crash", "resume": False}]
    for name in ("figure3.png", "errors.png", "adaptive_gain.png", "tail.png", "graph.png"):
        assert (faulted / name).stat().st_size > 5000, name


def test_health_warnings_in_your_own_tests(lftrack_run: Any) -> None:
    """Half a second of delay on every link: worse than the consensus baseline (as in the sweep test)."""
    slow = lftrack_run("paper-first-order", faults={"default": {"delay": 0.5}}, duration=20.0)
    assert "worse_than_baseline" in health_warnings(slow)
    assert "worse_than_baseline" not in health_warnings(slow, ignore=["worse_than_baseline"])
    clean = lftrack_run("paper-first-order", faults={}, duration=20.0)
    assert "worse_than_baseline" not in health_warnings(clean)
    ideal = lftrack.simulate("paper-first-order", dt=0.01, method="euler", duration=10.0)
    assert ideal.metrics["health"]["baseline"]["algorithm"] == "consensus-first-order"
