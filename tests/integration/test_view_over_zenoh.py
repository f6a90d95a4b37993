"""``lftrack view --run ID``: attach to a running run over Zenoh, with no access to its disk, joining late.

Real agent processes on loopback, started by a collector that reads their files from a shared folder (so it
never releases them: they linger 60 s after the end, as agents on other machines wait for a collector). The
view joins after a third of the run; it must mirror every agent's telemetry file byte for byte, the start it
missed included (fetched from the agents' queryables), serve the page, and stop on SIGINT (``interrupted``,
exit 130, as every command).
"""

from __future__ import annotations

import re
import signal
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest

from lftrack import scenarios
from lftrack.agents.runtime.command import agent_command, agent_scenario_file, python_command
from lftrack.agents.runtime.launch import mesh
from lftrack.agents.runtime.telemetry import read_records
from lftrack.transport.zenoh_link import free_tcp_endpoint

pytestmark = [pytest.mark.integration, pytest.mark.timeout(600)]

DURATION, SPEED, RUN = 12.0, 2.0, "lateview"


def _read_url(log: Path, timeout: float = 120.0) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if m := re.search(r"(http://\S+)", log.read_text(errors="replace")):
            return m.group(1)
        time.sleep(0.2)
    raise AssertionError(f"lftrack view printed no URL: {log.read_text(errors='replace')[-2000:]}")


def test_a_late_view_mirrors_every_agent_from_the_start(tmp_path: Path) -> None:
    sc = scenarios.load("paper-first-order")
    source = agent_scenario_file(sc, tmp_path / "source")
    endpoints = {a: free_tcp_endpoint() for a in sc.agent_ids}
    dials = mesh(sc, endpoints)
    shared = tmp_path / "shared"  # the collector's; the view never reads it
    shared.mkdir()
    procs = [subprocess.Popen(python_command(agent_command(str(source), a, run=RUN, out=shared, listen=[endpoints[a]],
                                                           connect=dials[a], speed=SPEED, duration=DURATION,
                                                           extra=["--linger", "60"])),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
             for a in sc.agent_ids]
    connect = [arg for e in endpoints.values() for arg in ("-e", e)]
    collector = subprocess.Popen(python_command(["collect", "--scenario", str(source), "--run", RUN, "--telemetry",
                                                 str(shared), "--out", str(tmp_path / "collected"), "--speed",
                                                 f"{SPEED:g}", "--duration", f"{DURATION:g}", *connect]),
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
    mirror, view_log = tmp_path / "mirror", tmp_path / "view.log"
    view = None
    try:
        leader = shared / "leader.telemetry"
        deadline = time.monotonic() + 180
        while not (leader.exists() and any(r["k"] == "tick" and r["t"] >= DURATION / 3 for r in read_records(leader))):
            assert time.monotonic() < deadline and collector.poll() is None, "the run never got going"
            time.sleep(0.2)
        with view_log.open("wb") as log:
            view = subprocess.Popen(python_command(["view", "--run", RUN, "--scenario", str(source), "--out",
                                                    str(mirror), *connect]),
                                    stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        url = _read_url(view_log)
        with urllib.request.urlopen(url, timeout=60) as page:
            assert page.status == 200 and b"bokeh" in page.read().lower()
        assert collector.wait(timeout=300) == 0, "the collector failed"
        deadline = time.monotonic() + 50  # the agents linger 60 s after the end

        def differing() -> list[str]:
            return [a for a in sc.agent_ids if not (mirror / "agents" / f"{a}.telemetry").is_file()
                    or (mirror / "agents" / f"{a}.telemetry").read_bytes() != (shared / f"{a}.telemetry").read_bytes()]

        while differing() and time.monotonic() < deadline:
            time.sleep(0.5)
        assert differing() == [], f"mirrored files differ from the agents' own: {view_log.read_text()[-3000:]}"
        first = read_records(mirror / "agents" / "leader.telemetry")[0]
        assert first["k"] == "event" and first["what"] == "start"  # the part before the view joined is there
        view.send_signal(signal.SIGINT)
        assert view.wait(timeout=60) == 130, view_log.read_text()[-2000:]
    finally:
        for proc in [*procs, collector, *([view] if view is not None else [])]:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
