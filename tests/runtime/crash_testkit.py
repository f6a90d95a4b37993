"""Helpers of the crash-survival tests: find agent processes, poll on conditions, small file systems.

Waits poll a condition with a generous deadline (the machine is shared and busy); nothing is timed. A test that
needs root (``mount``) skips with the reason outside CI and fails under ``CI=true``.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest

from lftrack.agents.runtime.telemetry import read_records
from lftrack.agents.testing.processes import agent_processes

LONG = 120.0  # seconds: the deadline of every wait (a condition is polled, never a sleep)


def unavailable(reason: str) -> None:
    """Skip outside CI; under ``CI=true`` a missing resource is a failure."""
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(f"CI=true but {reason}", pytrace=False)
    pytest.skip(reason)


def wait_for(condition: Callable[[], Any], what: str, timeout: float = LONG, every: float = 0.1) -> Any:
    """Poll ``condition`` until it returns something true (returned), or fail saying ``what`` never happened."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(every)
    pytest.fail(f"{what}: not within {timeout:g} s")


def agent_pids(out: Path, agent: str | None = None) -> list[int]:
    """Pids of the ``lftrack agent`` processes writing into ``out/agents`` (of ``agent`` only, if given)."""
    return sorted(agent_processes(str(Path(out) / "agents"), agent))


def ticks(path: Path) -> list[dict[str, Any]]:
    """The tick records of a telemetry file (empty while it does not exist)."""
    return [r for r in read_records(path) if r.get("k") == "tick"] if Path(path).exists() else []


def ticking_past(out: Path, agents: Sequence[str], t: float) -> bool:
    """Every one of ``agents`` has flushed a tick later than simulated time ``t``."""
    return all((tk := ticks(Path(out) / "agents" / f"{a}.telemetry")) and tk[-1]["t"] > t for a in agents)


def lftrack(*args: str, **kw: Any) -> subprocess.Popen[str]:
    """``python -m lftrack ARGS`` in its own session, stdout and stderr merged (read with ``communicate``)."""
    return subprocess.Popen([sys.executable, "-m", "lftrack", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True, **kw)


@contextlib.contextmanager
def tmpfs(path: Path, size: str, *, read_only: bool = False) -> Iterator[Path]:
    """A tmpfs of ``size`` at ``path``, unmounted after; ``read_only``: with an empty folder ``existing`` in it,
    then remounted read-only (``chmod`` would not stop root)."""
    if os.geteuid() != 0:
        unavailable("mounting a tmpfs needs root")
    path.mkdir(parents=True, exist_ok=True)
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True,
                             text=True)
    if mounted.returncode != 0:
        unavailable(f"cannot mount a tmpfs: {mounted.stderr.strip()}")
    try:
        if read_only:
            (path / "existing").mkdir()
            subprocess.run(["mount", "-o", "remount,ro", str(path)], check=True, capture_output=True)
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)
