"""``lftrack run``: the paper's scenarios as separate processes over real Zenoh on loopback.

A real run is checked by what holds at any CPU load (:mod:`lftrack.agents.testing.soundness`: it completes, it
equals its own replay, every tick slot is ticked or counted missed, messages flow); how well the same agents
track is checked in virtual time, where it is deterministic. Why real runs track less well than the ideal graph:

Tolerances. The distributed run is compared with the ideal graph integrated by Euler at the agents'
tick (5 ms at the scenarios' 200 Hz). An agent can only use what its neighbours sent at their last
tick, so every exchanged estimate is up to one tick (plus delivery and scheduling jitter) older than
in the ideal step, and the first tick runs with an empty mailbox. The sliding-mode input observer
reacts to that staleness with larger chattering, d_i grows faster, and the trajectories drift apart.
A deterministic lock-step run of the agent cores with one-tick delays and no network at all (200 Hz,
60 s) shows the same: max tracking error over the last 20 s 0.21 in first order (ideal graph at the
same tick: 0.095) and 0.79 in second order (ideal: 0.38); the second-order cascade of observers
amplifies the delay most. Measured here over Zenoh at speed 2: tracking error over the last 5 s below
0.3 (first order) and 0.63 (second order, from initial offsets of 3) on a quiet machine; on a loaded one
anything, which is why those bounds now apply in virtual time only.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.analysis.timeseries_io import load_npz
from lftrack.agents.runtime.launch import run_to_dir
from lftrack.agents.runtime.virtual import run_virtual_to_dir
from lftrack.agents.testing.processes import agent_processes
from lftrack.agents.testing.soundness import assert_sound

pytestmark = [pytest.mark.integration]

SPEED = 2.0  # 60 simulated seconds in 30 wall seconds; 200 Hz simulated = 400 Hz wall per agent


@pytest.mark.parametrize("name", ["paper-first-order", "paper-second-order"])
def test_paper_scenario_over_zenoh_is_sound_at_any_load(tmp_path: Path, name: str) -> None:
    scenario = scenarios.load(name)
    out = tmp_path / "run"
    metrics = run_to_dir(scenario, out, speed=SPEED)
    assert_sound(out)  # complete, equal to its replay, every tick slot accounted, messages flow
    for agent, stats in metrics["network"]["agents"].items():
        assert stats["rejected"] == {}, agent
    ts, _ = load_npz(out / "timeseries.npz")
    assert not np.isinf(ts["x"]).any()  # NaN where a tick was late (no value on the grid), never infinite
    assert "deviation_from_ideal" in metrics and metrics["tracking"]["tail_max"] is not None
    for png in ("figure3.png" if scenario.algorithm.order == 1 else "figure4.png", "errors.png"):
        assert (out / png).stat().st_size > 10_000


# Tracking of the same agents, in virtual time (deterministic): tail max |x_i - x0| measured 0.213 (first order;
# ideal graph at the same tick 0.095) and 0.788 (second order; ideal 0.384), RMS deviation from that ideal run
# 0.066 and 0.272, from initial offsets of 3.
@pytest.mark.parametrize(("name", "final_bound", "dev_rms"), [
    ("paper-first-order", 0.3, 0.1),
    ("paper-second-order", 1.0, 0.4),
])
def test_paper_scenario_agents_track_in_virtual_time(tmp_path: Path, name: str, final_bound: float,
                                                     dev_rms: float) -> None:
    metrics = run_virtual_to_dir(scenarios.load(name), tmp_path / "virtual", progress=False)
    assert metrics["tracking"]["tail_max"] < final_bound, metrics["tracking"]
    assert metrics["deviation_from_ideal"]["x"]["rms"] < dev_rms


def test_sigint_to_the_launcher_leaves_no_agent_and_says_so(tmp_path: Path) -> None:
    out = tmp_path / "interrupted"
    proc = subprocess.Popen([sys.executable, "-m", "lftrack", "run", "paper-first-order", "--out", str(out),
                             "--speed", "1"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # wait until the agents are ticking
            telemetry = list((out / "agents").glob("*.telemetry")) if (out / "agents").exists() else []
            if len(telemetry) == 6 and all(p.stat().st_size > 0 for p in telemetry):
                break
            time.sleep(0.2)
        else:
            pytest.fail("the agents never started")
        assert len(agent_processes(str(out))) == 6
        os.kill(proc.pid, signal.SIGINT)
        output, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, output.decode()
    assert agent_processes(str(out)) == {}
    status = json.loads((out / "status.json").read_text())
    assert status["state"] == "interrupted" and "SIGINT" in status["detail"]
    assert not (out / "metrics.json").exists()
