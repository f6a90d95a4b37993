"""The paper's first-order scenario deployed with ``docker stack deploy`` on a single-node Docker Swarm.

The checked-in ``docker-stack.yml`` (``lftrack compose paper-first-order --swarm``) runs the agents as swarm
services on the stack's overlay network, with no volume at all: the collector rebuilds every agent's telemetry
from what came over Zenoh and writes the run directory into its bind-mounted folder. The run is checked by
what holds at any load (:func:`~lftrack.agents.testing.soundness.assert_sound`).

The swarm is initialized on loopback (``--advertise-addr 127.0.0.1``) when the engine is in none, and left again
afterwards; an engine that already is a swarm manager is used as it is and stays one. A lock keeps two swarm
tests of this machine (a developer's and CI's) from leaving each other's swarm.
"""

from __future__ import annotations

import fcntl
import json
import os
import secrets
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from compose_testkit import REPO, run, unavailable

from lftrack.agents.compose import compose_file
from lftrack.agents.testing.soundness import assert_sound

pytestmark = [pytest.mark.docker, pytest.mark.slow, pytest.mark.timeout(900)]

STACK_FILE = REPO / "docker-stack.yml"
LOCK = Path("/run/lock" if Path("/run/lock").is_dir() else "/tmp") / "lftrack-swarm-test.lock"
DURATION, SPEED = 30.0, 2.0
DONE = ("Complete", "Failed", "Rejected", "Shutdown", "Orphaned")  # a task state the collector's task ends in


def test_checked_in_stack_file_is_what_lftrack_compose_prints() -> None:
    assert compose_file("paper-first-order", swarm=True) == STACK_FILE.read_text(), (
        "regenerate: lftrack compose paper-first-order --swarm > docker-stack.yml")


@pytest.fixture
def swarm(docker_engine: None) -> Iterator[None]:
    """A swarm manager to deploy on: this engine's, or one initialized (and afterwards left) here."""
    with open(LOCK, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        state = run("docker", "info", "--format",
                    "{{.Swarm.LocalNodeState}} {{.Swarm.ControlAvailable}}").stdout.split()
        ours = False
        if state == ["inactive", "false"]:
            init = run("docker", "swarm", "init", "--advertise-addr", "127.0.0.1", "--listen-addr", "127.0.0.1:2377",
                       timeout=120)
            if init.returncode != 0:
                unavailable(f"docker swarm init failed: {init.stderr.strip()[:300]}")
            ours = True
        elif state != ["active", "true"]:
            unavailable(f"this engine is in a swarm it does not manage (state {state}): cannot deploy a stack")
        try:
            yield
        finally:
            if ours:
                left = run("docker", "swarm", "leave", "--force", timeout=120)
                assert left.returncode == 0, left.stderr


def _collector_state(stack: str) -> str:
    out = run("docker", "service", "ps", f"{stack}_collector", "--no-trunc", "--format", "{{.CurrentState}}")
    return out.stdout.strip().splitlines()[0] if out.returncode == 0 and out.stdout.strip() else ""


def _remove(stack: str, timeout: float = 180.0) -> list[str]:
    """``docker stack rm``, then until the stack's containers and networks are gone; returns what is left."""
    run("docker", "stack", "rm", stack, timeout=120)
    label = f"label=com.docker.stack.namespace={stack}"
    deadline = time.monotonic() + timeout
    while True:
        left = (run("docker", "ps", "-a", "-q", "--filter", label).stdout.split()
                + run("docker", "network", "ls", "-q", "--filter", label).stdout.split())
        if not left or time.monotonic() > deadline:
            return left
        time.sleep(1.0)


def test_stack_deploy_writes_a_complete_run_directory(lftrack_image: str, swarm: None, tmp_path: Path) -> None:
    stack = f"lftrack_swarm_{secrets.token_hex(3)}"
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    env = {**os.environ, "LFTRACK_IMAGE": lftrack_image, "LFTRACK_RUN_DIR": str(run_dir),
           "LFTRACK_UID": str(os.getuid()), "LFTRACK_GID": str(os.getgid()), "LFTRACK_RUN": stack.replace("_", "-"),
           "LFTRACK_DURATION": f"{DURATION:g}", "LFTRACK_SPEED": f"{SPEED:g}"}
    deploy = run("docker", "stack", "deploy", "--resolve-image", "never", "-c", str(STACK_FILE), stack, env=env,
                 timeout=180)
    try:
        assert deploy.returncode == 0, deploy.stderr
        deadline = time.monotonic() + 600.0
        while not _collector_state(stack).startswith(DONE):
            assert time.monotonic() < deadline, f"the collector never finished: {_collector_state(stack)!r}"
            time.sleep(2.0)
        state = _collector_state(stack)
        logs = run("docker", "service", "logs", "--raw", f"{stack}_collector", timeout=60)
        (tmp_path / "collector.log").write_text(logs.stdout + logs.stderr)
        assert state.startswith("Complete"), f"{state}\n{(logs.stdout + logs.stderr)[-4000:]}"
        volumes = run("docker", "volume", "ls", "-q", "--filter", f"label=com.docker.stack.namespace={stack}")
        assert volumes.stdout.split() == []  # nothing shared on disk: what the collector wrote came over Zenoh
    finally:
        left = _remove(stack)
    assert left == [], f"stack {stack} left {left}"
    assert json.loads((run_dir / "status.json").read_text())["state"] == "complete"
    assert sorted(p.name for p in (run_dir / "agents").iterdir()) == [
        f"{a}.telemetry" for a in ("f1", "f2", "f3", "f4", "f5", "leader")]
    metrics = json.loads((run_dir / "metrics.json").read_text())
    stream = metrics["launcher"]["telemetry_stream"]["agents"]
    assert sorted(stream) == ["f1", "f2", "f3", "f4", "f5", "leader"]
    assert all(s["ended"] and s["missing_bytes"] == 0 for s in stream.values()), stream
    assert_sound(run_dir)
    print(f"\n[swarm] tail_max={metrics['tracking']['tail_max']:.3f} "
          f"on_time={ {a: round(s['on_time_fraction'], 3) for a, s in metrics['network']['agents'].items()} }")
