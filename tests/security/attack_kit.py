"""An attacker on loopback against ``lftrack run``: a plain zenoh-python peer session connected to the agents.

:class:`LiveRun` runs ``python -m lftrack run SCENARIO`` as its own process (as a user would) and finds the agents'
endpoints the way a local attacker can: in their command lines (``/proc/<pid>/cmdline``). :class:`Attacker` opens
a zenoh session that listens nowhere, connects to every agent, sniffs ``lftrack/**`` (so it learns the run's data
keys and the current simulated time from the genuine stamps) and puts whatever it likes. Every attack is bounded
(a fixed number of puts) and stops by itself; nothing leaves loopback.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from lftrack.agents.testing.processes import agent_processes, argument_of
from lftrack.transport import keys
from lftrack.transport.errors import WireError
from lftrack.transport.wire import decode

SCENARIO = "paper-first-order"
DURATION = 40.0  # simulated s: the 20 s tail window is [20, 40], after the transient
SPEED = 2.0  # 20 wall seconds per run
ATTACK_AT = 24.0  # simulated s: inside the tail window, early enough to see its effect there


@dataclass
class LiveRun:
    """``lftrack run`` in a subprocess, writing ``out``."""

    out: Path
    scenario: str = SCENARIO
    duration: float = DURATION
    speed: float = SPEED
    run: str | None = None
    extra: Sequence[str] = ()
    proc: subprocess.Popen[bytes] | None = field(default=None, init=False)

    def start(self) -> LiveRun:
        args = [sys.executable, "-m", "lftrack", "run", self.scenario, "--out", str(self.out), "--duration",
                repr(self.duration), "--speed", repr(self.speed), *(["--run", self.run] if self.run else []),
                *self.extra]
        self.out.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log, "wb") as log:  # a file, not a pipe: nobody has to drain it while the run goes on
            self.proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                                         stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        return self

    @property
    def log(self) -> Path:
        return self.out.parent / f"{self.out.name}.launcher.log"

    def endpoints(self, agents: int = 6, timeout: float = 60.0) -> dict[str, str]:
        """Agent id -> the endpoint it listens on, read from the agents' command lines (once all are up)."""
        deadline = time.monotonic() + timeout
        marker = str(self.out)
        while time.monotonic() < deadline:
            found = {argument_of(args, "--id"): argument_of(args, "-l") for args in agent_processes(marker).values()
                     if "-l" in args and "--id" in args}
            if len(found) == agents:
                return found
            if self.proc is not None and self.proc.poll() is not None:
                break
            time.sleep(0.1)
        raise AssertionError(f"the agents of {self.out} did not come up:\n{self.output()}")

    def run_id(self) -> str:
        """The run id the agents were given (``--run``), read from their command lines."""
        for args in agent_processes(str(self.out)).values():
            if "--run" in args:
                return str(argument_of(args, "--run"))
        raise AssertionError(f"no agent of {self.out} is running")

    def wait(self, timeout: float = 180.0) -> dict[str, Any]:
        """Wait for the run to end; its metrics (fails with the launcher's output if it did not complete)."""
        assert self.proc is not None
        try:
            self.proc.wait(timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
        assert self.proc.returncode == 0, self.output()
        return json.loads((self.out / "metrics.json").read_text())

    def output(self) -> str:
        try:
            return self.log.read_text(errors="replace")[-4000:]
        except OSError:
            return ""

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


class Attacker:
    """A zenoh peer on loopback, connected to ``endpoints``, that listens nowhere and sniffs ``lftrack/**``."""

    def __init__(self, endpoints: Sequence[str], *, config: zenoh.Config | None = None) -> None:
        if config is None:
            config = zenoh.Config()
            for key, value in (("mode", '"peer"'), ("scouting/multicast/enabled", "false"),
                               ("scouting/gossip/enabled", "false"), ("listen/endpoints", "[]"),
                               ("connect/retry", "{period_init_ms: 100, period_max_ms: 500}")):
                config.insert_json5(key, value)
        config.insert_json5("connect/endpoints", json.dumps(list(endpoints)))
        self.endpoints = list(endpoints)
        self.session = zenoh.open(config)
        self.seen: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self._stamp = -1.0  # the newest leader stamp seen: the run's simulated time, as far as the attacker knows
        self._sub = self.session.declare_subscriber("lftrack/**", self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        with self._lock:
            if len(self.seen) < 200_000:
                self.seen.append((key, payload))
        if key.count("/") == 3 and key.split("/")[2] == "leader":
            with contextlib.suppress(WireError):
                self._stamp = max(self._stamp, decode(payload).stamp)

    def data_run(self, timeout: float = 30.0) -> str:
        """The run id of the data keys the agents publish on (learnt from their traffic)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                for key, _ in self.seen:
                    try:
                        return keys.parse_data_key(key)[0]
                    except ValueError:
                        continue
            time.sleep(0.05)
        raise AssertionError("no data traffic seen")

    def captured(self, predicate: Callable[[str], bool]) -> list[tuple[str, bytes]]:
        with self._lock:
            return [(k, p) for k, p in self.seen if predicate(k)]

    def sim_now(self) -> float:
        return self._stamp

    def wait_sim(self, t: float, timeout: float = 90.0) -> float:
        """Until the genuine leader stamps reach simulated time ``t``; returns the stamp seen."""
        deadline = time.monotonic() + timeout
        while self._stamp < t:
            if time.monotonic() > deadline:
                raise AssertionError(f"the run never reached t = {t} (last leader stamp {self._stamp})")
            time.sleep(0.01)
        return self._stamp

    def put(self, key: str, payload: bytes) -> None:
        """A reliable put (congestion control BLOCK): on loopback every one arrives, so counts are exact."""
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def delivered(self, timeout: float = 60.0) -> int:
        """Block until every agent has answered a query sent after the attack's puts; the number that answered.

        A reply means the agent's session received every earlier put (one connection to each agent, first in,
        first out at one priority): its subscriber callbacks have queued them for the agent's loop. It asks each
        agent's telemetry file queryable for no bytes (``from=0;to=0``)."""
        expected = len(self.endpoints)
        replies = self.session.get("lftrack/*/control/files/*?from=0;to=0", target=zenoh.QueryTarget.ALL,
                                   consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout)
        answered = {str(r.ok.key_expr) for r in replies if r.ok is not None}
        assert len(answered) >= expected, (f"only {sorted(answered)} of {expected} agents answered the delivery "
                                           f"query (waited up to {timeout} s; an agent that has ended answers none)")
        return len(answered)

    def close(self, linger: float = 2.0) -> None:
        """Close after ``linger`` s: a put returns once queued, and closing drops what is still queued."""
        time.sleep(linger)
        self._sub.undeclare()
        self.session.close()

    def __enter__(self) -> Attacker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
