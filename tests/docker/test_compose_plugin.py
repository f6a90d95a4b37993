"""A scenario that names a third-party algorithm (examples/pi_consensus.py) runs as a compose stack:
``lftrack compose --pythonpath`` mounts the plug-in folder into every container."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from compose_testkit import REPO, Stack

from lftrack.agents.runtime.telemetry import read_records

pytestmark = [pytest.mark.docker, pytest.mark.timeout(600)]


def test_a_plugin_algorithm_runs_in_containers(stack: Stack, tmp_path: Path) -> None:
    compose = tmp_path / "docker-compose.yml"
    subprocess.run([sys.executable, "-m", "lftrack", "compose", str(REPO / "examples" / "pi-consensus.toml"),
                    "--pythonpath", str(REPO / "examples"), "--out", str(compose)], check=True, cwd=REPO,
                   env={"PYTHONPATH": str(REPO / "examples")}, stdin=subprocess.DEVNULL, timeout=60)
    stack.files = [compose]
    stack.env.update(LFTRACK_SPEED="4", LFTRACK_DURATION="20")
    up = stack.compose("up", "--no-build", "--abort-on-container-exit", "--exit-code-from", "collector",
                       timeout=400)
    assert up.returncode == 0, up.stdout[-4000:] + up.stderr[-2000:]
    assert json.loads((stack.run_dir / "status.json").read_text())["state"] == "complete"
    metrics = json.loads((stack.run_dir / "metrics.json").read_text())
    assert metrics["algorithm"] == "pi-consensus"
    ticks = [r for r in read_records(stack.run_dir / "agents" / "f3.telemetry") if r["k"] == "tick"]
    assert ticks and set(ticks[-1]["v"]) == {"x", "u", "w"}  # the plug-in ran inside the container
