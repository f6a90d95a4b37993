"""The coordinator of a run: waits for every agent's liveliness token, hands out ``t0``, follows the run.

Used by ``lftrack run`` (local processes) and ``lftrack collect`` (compose stacks, several machines). With the
run's start token, every start it sends is signed (:func:`~lftrack.transport.wire.start_mac`), so its agents take
no other. Tokens of ids that are not agents of the run are ignored; at most :data:`MAX_EVENTS` token changes are
recorded (the rest are counted in ``events_dropped``), so a peer that toggles tokens cannot grow it without bound.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Mapping
from typing import Any

from lftrack.agents.progress import Progress
from lftrack.transport import keys
from lftrack.transport.keys import control_key, coordinator_key
from lftrack.transport.wire import StartMessage, encode_start

__all__ = ["Coordinator", "PresenceTimeout"]

START_LEAD_S = 1.0  # wall seconds between handing out t0 and t0 itself
START_REPEATS = 5  # the start message is idempotent: repeat it for agents whose subscription is late
MAX_EVENTS = 10_000  # token changes recorded per run


class PresenceTimeout(RuntimeError):
    """Not every agent showed up; the message names the missing ones."""


class Coordinator:
    def __init__(self, transport: Any, run: str, agents: list[str], *, speed: float, duration: float,
                 start_token: bytes | None = None) -> None:
        self.transport, self.run, self.agents = transport, run, list(agents)
        StartMessage(time.time(), duration, speed)  # a ValueError now, not after every agent showed up
        self.speed, self.duration, self.start_token = speed, duration, start_token
        self.present: set[str] = set()
        self.events: list[dict[str, Any]] = []
        self.events_dropped = 0  # token changes beyond MAX_EVENTS
        self.t0: float | None = None
        self.display: Any = None  # what shows the run's progress (a LiveSummary); default a Progress bar
        self._changed = asyncio.Event()
        transport.declare_token(coordinator_key(run))
        transport.watch_tokens(keys.alive_pattern(run), self._on_token)

    def _on_token(self, key: str, alive: bool) -> None:
        try:
            _, agent = keys.parse_alive_key(key)
        except ValueError:
            return
        if agent not in self.agents:  # not an agent of this run (a stray or forged token)
            return
        (self.present.add if alive else self.present.discard)(agent)
        t = None if self.t0 is None else self.speed * (time.time() - self.t0)
        if len(self.events) < MAX_EVENTS:
            self.events.append({"t": t, "agent": agent, "what": "alive" if alive else "lost"})
        else:
            self.events_dropped += 1
        self._changed.set()

    def start_payload(self) -> bytes:
        """The start message of this run (``t0`` must be set), signed with the start token if there is one."""
        if self.t0 is None:
            raise RuntimeError("the run has no t0 yet: start_and_follow() hands it out")
        return encode_start(StartMessage(self.t0, self.duration, self.speed), token=self.start_token, run=self.run)

    async def wait_present(self, timeout: float, procs: Mapping[str, Any] | None = None) -> None:
        """Until every agent's token is present; fails early if a child process already exited."""
        deadline = time.monotonic() + timeout
        while not set(self.agents) <= self.present:
            dead = {a: p.returncode for a, p in (procs or {}).items() if p.returncode is not None}
            if dead:
                raise PresenceTimeout(f"agent process(es) exited before the start: {dead} (see their logs)")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                missing = sorted(set(self.agents) - self.present)
                raise PresenceTimeout(f"agents {missing} did not appear within {timeout:g} s on "
                                      f"{keys.alive_pattern(self.run)}; check their endpoints and logs")
            self._changed.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._changed.wait(), min(remaining, 0.5))

    async def start_and_follow(self) -> None:
        """Hand out ``t0``, then show progress until the run's end in simulated time."""
        self.t0 = time.time() + START_LEAD_S
        payload = self.start_payload()
        end = self.t0 + self.duration / self.speed
        with self.display or Progress(self.duration, f"run {self.run}") as bar:
            for _ in range(START_REPEATS):
                self.transport.reliable_publish(control_key(self.run), payload)
                await asyncio.sleep(START_LEAD_S / (START_REPEATS + 1))
            while (now := time.time()) < end:
                lost = sorted(set(self.agents) - self.present)
                bar.update(max(0.0, self.speed * (now - self.t0)), f"lost: {','.join(lost)}" if lost else "")
                await asyncio.sleep(min(0.25, max(end - now, 0.0)))
