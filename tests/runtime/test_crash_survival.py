"""Results survive any one process of ``lftrack run``: an agent killed with SIGKILL, the launcher killed, a full disk.

Real processes over Zenoh on loopback, so nothing here asserts timing or tracking quality (the machine is
shared and busy): only what must hold at any load. A dead agent is marked at its last record and its data ends
there; every survivor runs to the end (its closing stats record, every tick slot of the run accounted for as a
tick or a missed tick); the status, its reason and the report say which agent died when.
"""

from __future__ import annotations

import json
import os
import signal
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from crash_testkit import LONG, agent_pids, lftrack, ticking_past, ticks, tmpfs, wait_for

from lftrack import scenarios
from lftrack.agents.analysis.timeseries_io import load_npz
from lftrack.agents.runtime.launch import run_to_dir
from lftrack.agents.runtime.telemetry import read_records

pytestmark = [pytest.mark.integration]

SCENARIO = "paper-first-order"  # 6 agents at 200 Hz
SPEED = 2.0
DURATION = 14.0  # simulated s: 7 wall s of run
KILL_AFTER = 4.0  # simulated s: the victim dies once it has flushed a tick past this


def _survivor_ran_to_the_end(out: Path, agent: str, rate: float) -> None:
    records = read_records(out / "agents" / f"{agent}.telemetry")
    stats = [r for r in records if r.get("k") == "stats"]
    assert stats, f"{agent}: no closing stats record"
    assert not [r for r in records if r.get("what") in ("stopped early", "died")], agent
    slots = sum(1 for r in records if r.get("k") == "tick") + stats[-1].get("missed", 0)
    assert slots >= 0.95 * DURATION * rate, f"{agent}: {slots} tick slots of {DURATION * rate:g}"


def _dead_agent_marked(out: Path, metrics: dict[str, Any], victim: str) -> float:
    """The victim's ``died`` event: SIGKILL, at its last flushed record (a tick, or a message that arrived after
    it). Returns that time."""
    records = read_records(out / "agents" / f"{victim}.telemetry")
    last_t = max(r["t"] for r in records if isinstance(r.get("t"), int | float) and r.get("what") != "died")
    assert last_t - ticks(out / "agents" / f"{victim}.telemetry")[-1]["t"] < 0.5  # within a flush of its last tick
    (death,) = metrics["deaths"]
    assert (death["agent"], death["signal"], death["exit_code"]) == (victim, "SIGKILL", -signal.SIGKILL)
    assert death["t"] == last_t and KILL_AFTER < last_t < DURATION
    events = metrics["network"]["agents"][victim]["events"]
    assert [e for e in events if e["what"] == "died"] == [death]
    status = json.loads((out / "status.json").read_text())
    assert status["state"] == "degraded", status
    assert victim in status["detail"] and "SIGKILL" in status["detail"] and f"{last_t:.2f}" in status["detail"]
    report = (out / "report.md").read_text()
    assert f"**{victim}** killed by SIGKILL at t = {last_t:.3f} s" in report
    assert f"{victim} dead (its process died) from" in report  # the Faults section, shaded on the figures
    return last_t


def _kill_when_ticking(out: Path, victim: str) -> None:
    wait_for(lambda: ticking_past(out, [victim], KILL_AFTER), f"{victim} ticking past t = {KILL_AFTER:g}")
    (pid,) = wait_for(lambda: agent_pids(out, victim), f"the process of {victim}")
    os.kill(pid, signal.SIGKILL)


def test_kill_9_of_a_follower_leaves_the_run_directory_degraded_with_every_survivor_complete(tmp_path: Path) -> None:
    scenario, out, victim = scenarios.load(SCENARIO), tmp_path / "run", "f3"
    proc = lftrack("run", SCENARIO, "--out", str(out), "--speed", str(SPEED), "--duration", str(DURATION))
    try:
        _kill_when_ticking(out, victim)
        output, _ = proc.communicate(timeout=LONG)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, output  # degraded: results written, and the exit code says something died
    assert "Traceback" not in output and f"degraded: {victim} killed by SIGKILL" in output
    metrics = json.loads((out / "metrics.json").read_text())
    died = _dead_agent_marked(out, metrics, victim)
    for agent in scenario.agent_ids:
        if agent != victim:
            _survivor_ran_to_the_end(out, agent, scenario.runtime.rate_of(agent))
    ts, _ = load_npz(out / "timeseries.npz")
    k = scenario.graph.ids.index(victim)
    has_data = np.isfinite(ts["x"][:, k, :]).all(axis=1)
    assert has_data.any() and ts["t"][has_data].max() <= died + 0.05  # NaN after its death (a tick of hold)
    assert (out / "figure3.png").exists() and agent_pids(out) == []


def test_kill_9_of_the_leader_leaves_the_run_directory_degraded(tmp_path: Path) -> None:
    """In this process, so a warning of the analysis on a leader-less tail (all-NaN x0) fails the test."""
    scenario, out, victim = scenarios.load(SCENARIO), tmp_path / "run", "leader"
    killer = threading.Thread(target=_kill_when_ticking, args=(out, victim), daemon=True)
    killer.start()
    metrics = run_to_dir(scenario, out, speed=SPEED, duration=DURATION)
    killer.join(timeout=1)
    died = _dead_agent_marked(out, metrics, victim)
    for agent in scenario.graph.ids:
        _survivor_ran_to_the_end(out, agent, scenario.runtime.rate_of(agent))
    ts, _ = load_npz(out / "timeseries.npz")
    has_x0 = np.isfinite(ts["x0"]).all(axis=1)
    assert has_x0.any() and ts["t"][has_x0].max() <= died + 0.05
    assert agent_pids(out) == []


def test_sigkill_of_the_launcher_stops_every_agent_and_the_next_reader_says_abandoned(tmp_path: Path) -> None:
    scenario, out = scenarios.load(SCENARIO), tmp_path / "run"
    proc = lftrack("run", SCENARIO, "--out", str(out), "--speed", "1", "--duration", "600")  # would run 10 min
    try:
        wait_for(lambda: ticking_past(out, scenario.agent_ids, 0.5), "every agent ticking")
        assert len(agent_pids(out)) == len(scenario.agent_ids)
        os.kill(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=LONG)
    finally:
        if proc.poll() is None:
            proc.kill()
    # The orphan rule of a lost coordinator waits 30 s (ORPHAN_GRACE_S): the parent-death signal is what stops
    # them here, and every agent says so in its telemetry.
    wait_for(lambda: agent_pids(out) == [], "every agent gone after the launcher's SIGKILL", timeout=25.0)
    for agent in scenario.agent_ids:
        events = [r for r in read_records(out / "agents" / f"{agent}.telemetry") if r.get("what") == "stopped early"]
        assert [e["why"] for e in events] == ["launcher gone"], agent
    assert json.loads((out / "status.json").read_text())["state"] == "running"  # nobody could write it
    status = lftrack("status", str(out))
    output, _ = status.communicate(timeout=LONG)
    assert status.returncode == 1 and output.startswith("abandoned (lftrack run"), output
    recorded = json.loads((out / "status.json").read_text())
    assert recorded["state"] == "abandoned" and f"pid {proc.pid}" in recorded["detail"]


def test_a_full_disk_fails_the_run_with_the_reason_and_no_traceback(tmp_path: Path) -> None:
    with tmpfs(tmp_path / "small", "200k") as small:
        out = small / "run"
        proc = lftrack("run", SCENARIO, "--out", str(out), "--speed", str(SPEED), "--duration", str(DURATION))
        try:
            output, _ = proc.communicate(timeout=LONG)
        finally:
            if proc.poll() is None:
                proc.kill()
        status = json.loads((out / "status.json").read_text())
        assert proc.returncode == 1, output
        assert "Traceback" not in output and "No space left on device" in output
        assert status["state"] == "failed" and "No space left on device" in status["detail"], status
        assert "could not write its telemetry" in status["detail"]  # the agents said why they stopped
        assert agent_pids(out) == []


def test_sigterm_of_the_launcher_leaves_interrupted_and_no_agent(tmp_path: Path) -> None:
    scenario, out = scenarios.load(SCENARIO), tmp_path / "run"
    proc = lftrack("run", SCENARIO, "--out", str(out), "--speed", "1", "--duration", "600")
    try:
        wait_for(lambda: ticking_past(out, scenario.agent_ids, 0.5), "every agent ticking")
        os.kill(proc.pid, signal.SIGTERM)
        output, _ = proc.communicate(timeout=LONG)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130 and "Traceback" not in output, output
    status = json.loads((out / "status.json").read_text())
    assert status["state"] == "interrupted" and "SIGTERM" in status["detail"], status
    assert agent_pids(out) == []
