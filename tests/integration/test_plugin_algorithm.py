"""The README's "write your own algorithm": the example plug-in (examples/pi_consensus.py) named by a scenario
file runs as real agent processes over Zenoh, with nothing of lftrack changed.

Tracking quality is checked in virtual time (deterministic); the real run is checked for what holds at any
load: it completes, every agent ticks, every link carries messages, every follower logs the plug-in's state.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import lftrack
from lftrack.agents.core.algorithms import ALGORITHMS
from lftrack.agents.runtime.telemetry import read_records

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
SCENARIO = EXAMPLES / "pi-consensus.toml"


@pytest.fixture
def on_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """The example module importable here and in every agent process (they inherit the environment)."""
    monkeypatch.syspath_prepend(str(EXAMPLES))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(EXAMPLES), os.environ.get("PYTHONPATH")])))


def test_the_plugin_beats_the_baseline_in_virtual_time(on_path: None) -> None:
    sc = lftrack.load_scenario(SCENARIO)
    assert sc.algorithm.name == "pi-consensus" and sc.params.extra == {"ki": 0.5}
    pi = lftrack.run_virtual(sc)
    baseline = lftrack.run_virtual(dataclasses.replace(sc, algorithm=ALGORITHMS["consensus-first-order"]))
    # a leader at constant velocity: the baseline trails at a fixed lag, the integral action removes it
    assert baseline.metrics["tracking"]["tail_max"] > 1.0
    assert pi.metrics["tracking"]["tail_max"] < 0.1 * baseline.metrics["tracking"]["tail_max"]


@pytest.mark.integration
def test_the_plugin_runs_as_real_processes(on_path: None, tmp_path: Path) -> None:
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "lftrack", "run", str(SCENARIO), "--duration", "8", "--out", str(out)]
    proc = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads((out / "status.json").read_text())["state"] == "complete"
    metrics = json.loads((out / "metrics.json").read_text())
    net = metrics["network"]
    assert set(net["agents"]) == {"leader", "f1", "f2", "f3", "f4", "f5"}
    assert all(a["ticks"] > 0 for a in net["agents"].values())
    assert all(link["received"] > 0 for link in net["links"].values()), net["links"]
    for f in ("f1", "f2", "f3", "f4", "f5"):
        ticks = [r for r in read_records(out / "agents" / f"{f}.telemetry") if r["k"] == "tick"]
        assert set(ticks[-1]["v"]) == {"x", "u", "w"}  # the plug-in's declared records


@pytest.mark.integration
def test_a_scenario_changed_in_python_reaches_the_agent_processes(tmp_path: Path) -> None:
    from lftrack.agents.core.profiles import Constant

    sc = lftrack.load_scenario("paper-first-order")
    changed = dataclasses.replace(sc, leader=dataclasses.replace(sc.leader, profiles=(Constant(-0.7),)),
                                  params=dataclasses.replace(sc.params, k1=3.0))
    result = lftrack.run(changed, out=tmp_path / "run", duration=3.0)
    leader = [r for r in result.records["leader"] if r["k"] == "tick"]
    assert leader and all(r["v"]["u0"] == [-0.7] for r in leader)  # the leader process ran the changed input
    loaded = lftrack.load_scenario(tmp_path / "run" / "agents" / "scenario.json")
    assert loaded.params.k1 == 3.0 and loaded.leader.profiles == (Constant(-0.7),)
