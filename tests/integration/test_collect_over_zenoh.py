"""``lftrack collect`` with no shared folder: every agent writes its telemetry where it runs (its own folder) and
streams it over Zenoh; the collector rebuilds each file byte for byte, fetching what it missed from the agent's
queryable, and writes the full run directory. Real agent processes on loopback.

The second test makes the collector miss a stretch of every agent's stream (chunks dropped on its side for a
few wall seconds, as a collector cut off or restarted would): what the queryables return fills the gap.
"""

from __future__ import annotations

import json
import subprocess
from collections import Counter
from pathlib import Path

import pytest

from lftrack import scenarios
from lftrack.agents.runtime import collect as collect_mod
from lftrack.agents.runtime.collect import CollectOptions, collect_to_dir
from lftrack.agents.runtime.command import agent_command, agent_scenario_file, python_command
from lftrack.agents.runtime.launch import mesh
from lftrack.agents.testing.soundness import assert_sound
from lftrack.transport.zenoh_link import ZenohOptions, free_tcp_endpoint

pytestmark = [pytest.mark.integration]

DURATION, SPEED = 16.0, 2.0


def _agents(tmp_path: Path, run: str) -> tuple[scenarios.Scenario, dict[str, str], list[subprocess.Popen[bytes]]]:
    sc = scenarios.load("paper-first-order")
    source = agent_scenario_file(sc, tmp_path / "source")
    endpoints = {a: free_tcp_endpoint() for a in sc.agent_ids}
    dials = mesh(sc, endpoints)
    procs = []
    for agent in sc.agent_ids:
        folder = tmp_path / "machines" / agent  # nobody else reads this folder
        folder.mkdir(parents=True)
        args = agent_command(str(source), agent, run=run, out=folder, listen=[endpoints[agent]],
                             connect=dials[agent], speed=SPEED, duration=DURATION, extra=["--linger", "60"])
        with open(folder / "log", "wb") as log:
            procs.append(subprocess.Popen(python_command(args), stdout=log, stderr=subprocess.STDOUT,
                                          stdin=subprocess.DEVNULL))
    return sc, endpoints, procs


def _collect(tmp_path: Path, run: str, sc: scenarios.Scenario, endpoints: dict[str, str],
             procs: list[subprocess.Popen[bytes]]) -> Path:
    out = tmp_path / "collected"
    try:
        collect_to_dir(sc, CollectOptions(run=run, telemetry=None, out=out, speed=SPEED, duration=DURATION),
                       ZenohOptions(connect=list(endpoints.values())))
        for proc in procs:  # released by the collector: they exit long before their 60 s linger
            assert proc.wait(timeout=30) == 0
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return out


def _identical(tmp_path: Path, out: Path, agents: list[str]) -> None:
    for agent in agents:
        original = (tmp_path / "machines" / agent / f"{agent}.telemetry").read_bytes()
        assert (out / "agents" / f"{agent}.telemetry").read_bytes() == original, agent


def test_collect_over_zenoh_rebuilds_every_file_and_the_run(tmp_path: Path) -> None:
    sc, endpoints, procs = _agents(tmp_path, "nodisk")
    out = _collect(tmp_path, "nodisk", sc, endpoints, procs)
    _identical(tmp_path, out, sc.agent_ids)
    metrics = json.loads((out / "metrics.json").read_text())
    stream = metrics["launcher"]["telemetry_stream"]
    assert all(s["ended"] and s["missing_bytes"] == 0 for s in stream["agents"].values()), stream
    assert_sound(out)  # agents/scenario.json is not there: the recorded scenario is used


def test_a_collector_that_misses_a_stretch_fills_it_from_the_agents(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    seen: Counter[str] = Counter()
    dropped: Counter[str] = Counter()
    hear = collect_mod.TelemetryStreams._on_chunk

    def on_chunk(self: collect_mod.TelemetryStreams, key: str, payload: bytes) -> None:
        seen[key] += 1
        if 3 <= seen[key] < 9:  # chunks 3 to 8 of every agent (flushes every 0.5 s: ~3 wall s of its run)
            dropped[key] += 1
            return
        hear(self, key, payload)

    monkeypatch.setattr(collect_mod.TelemetryStreams, "_on_chunk", on_chunk)
    sc, endpoints, procs = _agents(tmp_path, "deaf")
    out = _collect(tmp_path, "deaf", sc, endpoints, procs)
    assert len(dropped) == len(sc.agent_ids) and min(dropped.values()) == 6  # a stretch of every stream
    _identical(tmp_path, out, sc.agent_ids)
    stream = json.loads((out / "metrics.json").read_text())["launcher"]["telemetry_stream"]["agents"]
    assert all(s["fetched_bytes"] > 0 and s["missing_bytes"] == 0 for s in stream.values()), stream
    assert_sound(out)
