"""A follower paused with SIGSTOP for 5 s in a real run is not thrown off: its late tick is split into bounded
sub-steps (counted), and its position moves no more than the leader did meanwhile (it was thrown 1.28 -> 8.57 by
one 10 s Euler step before). Checked on what holds at any load: the telemetry of the run itself."""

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

from lftrack.agents.runtime.telemetry import read_records
from lftrack.agents.testing.processes import agent_processes

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]


def _pid_of(agent: str, telemetry: Path, run: subprocess.Popen[bytes], deadline: float) -> int:
    """The agent process whose command line has ``--id agent`` and ``--out telemetry``, once it is up."""
    while True:
        found = [pid for pid, args in agent_processes(str(telemetry), agent).items() if str(telemetry) in args]
        if found:
            return found[0]
        assert run.poll() is None and time.monotonic() < deadline, f"no process of {agent} with --out {telemetry}"
        time.sleep(0.1)


def _ticks(path: Path) -> list[dict]:
    return [r for r in read_records(path) if r.get("k") == "tick"] if path.exists() else []


def test_a_paused_follower_resumes_without_a_jump(tmp_path: Path) -> None:
    out = tmp_path / "run"
    run = subprocess.Popen([sys.executable, "-m", "lftrack", "run", "paper-first-order", "--duration", "25",
                            "--out", str(out)], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT)
    try:
        telemetry = out / "agents"
        deadline = time.monotonic() + 120
        pid = _pid_of("f3", telemetry, run, deadline)  # found while it runs, before its records are read
        t0 = None  # the run's start (wall), from f3's first record: the pause comes at t = 5 s by the clock, not
        while t0 is None:  # by re-reading a growing file (a loaded machine made that 15 s late)
            starts = [r for r in read_records(telemetry / "f3.telemetry") if r.get("what") == "start"] \
                if (telemetry / "f3.telemetry").exists() else []
            t0 = starts[0]["t0"] if starts else None
            assert run.poll() is None and time.monotonic() < deadline, "f3 never started"
            time.sleep(0.1)
        time.sleep(max(0.0, t0 + 5.0 - time.time()))
        try:
            os.kill(pid, signal.SIGSTOP)
        except ProcessLookupError:
            last = max((r["t"] for r in _ticks(telemetry / "f3.telemetry")), default=None)
            pytest.fail(f"f3 (pid {pid}) ended before it could be paused: its last tick t = {last}, the run "
                        f"{'ended' if run.poll() is not None else 'goes on'} (this test was starved of CPU)")
        time.sleep(5.0)
        os.kill(pid, signal.SIGCONT)
        output, _ = run.communicate(timeout=180)
    finally:
        if run.poll() is None:
            run.kill()
            run.communicate()  # reaped and its pipe closed: no ResourceWarning for the next test to trip over
    assert run.returncode == 0, output.decode(errors="replace")[-3000:]
    f3 = _ticks(telemetry / "f3.telemetry")
    t = np.array([r["t"] for r in f3])
    gap = int(np.argmax(np.diff(t)))
    before, after = f3[gap], f3[gap + 1]
    assert after["t"] - before["t"] > 4.0  # the pause
    leader = _ticks(telemetry / "leader.telemetry")
    tl = np.array([r["t"] for r in leader])
    x0 = np.array([r["v"]["x0"][0] for r in leader])
    during = (tl >= before["t"]) & (tl <= after["t"])
    leader_moved = float(np.max(np.abs(x0[during] - x0[during][0])))
    jump = abs(after["v"]["x"][0] - before["v"]["x"][0])
    assert jump <= leader_moved + 0.1, (jump, leader_moved)
    stats = [r for r in read_records(telemetry / "f3.telemetry") if r.get("k") == "stats"][-1]
    assert stats["late_steps"] >= 4.0 / 0.005  # split into sub-steps of at most one 5 ms period, counted
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["network"]["agents"]["f3"]["late_substeps"] == stats["late_steps"]
    assert metrics["health"]["timing"]["f3"]["late_substeps"] == stats["late_steps"]
    assert "late sub-steps" in (out / "report.md").read_text()  # the report shows the late ticks
