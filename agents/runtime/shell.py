"""The sans-IO agent shell: everything an agent does between its core and the world, for any clock.

:class:`AgentShell` owns inbox handling (decode, envelope check, the guard's stamp and value bounds, the core's
field check), rejection counting per reason and per link (rate-limited logging), ticks (publish every message,
count it, write the tick record), divergence (an event, then the agent stops) and the ``stats`` record. With
``record_inputs`` it also records every input of its core — each message handed to it (``rx``: arrival time and
the payload as received) and each restart — so that :mod:`~lftrack.agents.runtime.replay` can re-execute the
agent exactly.

It never sleeps, reads a clock or opens a socket: a clock drives it — the asyncio loop of
:mod:`~lftrack.agents.runtime.loop` in real time, the discrete-event scheduler of
:mod:`~lftrack.agents.runtime._virtual_agent` in virtual time — passing in the time and a ``publish`` function.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

from lftrack.agents.runtime.agent import AgentCore, DivergedError
from lftrack.agents.runtime.guard import MessageGuard
from lftrack.agents.runtime.telemetry import rx_record, tick_record
from lftrack.transport import keys
from lftrack.transport.errors import WireError
from lftrack.transport.wire import check_envelope, decode, encode

__all__ = ["AgentShell", "RejectLog", "ShellStatistics"]

_log = logging.getLogger("lftrack.agent")

Publish = Callable[[str, bytes], None]
Record = Callable[[Mapping[str, Any]], None]


class ShellStatistics(NamedTuple):
    """Counters of one agent since its shell was made (immutable snapshot)."""

    sent: Mapping[str, int]  # messages published, per destination
    received: Mapping[str, int]  # messages kept in the mailbox, per sender
    rejected: Mapping[str, int]  # messages refused, per reason (transport.errors.REJECT_REASONS)
    ticks: int  # ticks done
    missed: int  # tick slots skipped because the agent woke up more than a period late
    stale: int  # the core's: older than what the mailbox held
    overwritten: int  # the core's: replaced before a tick used them
    expired: int  # the core's: dropped for age
    late_steps: int  # the core's: sub-steps of ticks that came more than LATE_AFTER periods after the last
    rejected_from: Mapping[str, Mapping[str, int]]  # refused, per claimed sender (the key's; "other" if not a
    #                                                 sender of this agent), per reason


class RejectLog:
    """Log a rejection reason at most once per ``interval`` seconds of ``clock`` (with the count since)."""

    def __init__(self, agent: str, clock: Callable[[], float], interval: float = 5.0) -> None:
        self.agent, self.clock, self.interval = agent, clock, interval
        self._last: dict[str, float] = {}
        self._since: Counter[str] = Counter()

    def __call__(self, exc: WireError, key: str) -> None:
        now = self.clock()
        self._since[exc.reason] += 1
        if now - self._last.get(exc.reason, -math.inf) >= self.interval:
            _log.warning("%s: rejected %d message(s) (%s) on %s: %s", self.agent, self._since[exc.reason],
                         exc.reason, key[:200], exc.detail[:500])
            self._last[exc.reason] = now
            self._since[exc.reason] = 0


class AgentShell:
    """One agent of ``run`` around ``core``; ``record`` receives every telemetry record it makes.

    ``guard`` bounds stamps and values of what it accepts (:func:`~lftrack.agents.runtime.guard.guard_for` of the
    scenario; without one, :class:`~lftrack.agents.runtime.guard.MessageGuard`'s generic defaults)."""

    def __init__(self, core: AgentCore, *, run: str, record: Record,
                 reject_log: Callable[[WireError, str], None] | None = None,
                 guard: MessageGuard | None = None, record_inputs: bool = False) -> None:
        self.core, self.run, self.record, self.record_inputs = core, run, record, record_inputs
        self.guard = guard or MessageGuard()
        self.id = core.id
        self._keys = {dst: keys.data_key(run, core.id, dst) for dst in core.targets}
        self._reject_log = reject_log or (lambda exc, key: None)
        self._sent: Counter[str] = Counter()
        self._received: Counter[str] = Counter()
        self._rejected: Counter[str] = Counter()
        self._rejected_from: dict[str, Counter[str]] = {}
        self._ticks = self._missed = 0
        self.diverged = False
        self.ended = False  # set when the run ended: later payloads are ignored (its records are closed)
        self.last_t = 0.0  # time of the last tick

    @property
    def inbox_key(self) -> str:
        return keys.inbox_key(self.run, self.id)

    def on_data(self, key: str, payload: bytes, now: float) -> None:
        """One payload from the network, received at ``now``: kept, or counted as rejected. Never raises WireError."""
        if self.ended:
            return
        try:
            msg = decode(payload)
            check_envelope(msg, key=key, run=self.run, me=self.id, neighbours=self.core.senders)
            self.guard.check(msg, now)
            if self.record_inputs:  # what the core is handed, after every check of the shell
                self.record(rx_record(now, payload))
            kept = self.core.on_message(msg, now)
        except WireError as exc:
            self._rejected[exc.reason] += 1
            self._count_link(key, exc.reason)
            self._reject_log(exc, key)
            return
        if kept:
            self._received[msg.src] += 1

    def _count_link(self, key: str, reason: str) -> None:
        """Count a refusal on the link the key claims (bounded: senders of this agent, else ``"other"``)."""
        parts = key.split("/", 4)
        src = parts[2] if len(parts) == 4 and parts[2] in self.core.senders else "other"
        self._rejected_from.setdefault(src, Counter())[reason] += 1

    def tick(self, now: float, publish: Publish, *, late: float = 0.0) -> bool:
        """One tick at ``now``: publish its messages, write its record. False once the agent has diverged."""
        if self.diverged:
            return False
        try:
            messages = self.core.tick(now)
        except DivergedError as exc:  # non-finite estimates cannot go on the wire: this agent stops here
            self.diverged = True
            self.event(now, "diverged", detail=str(exc))
            return False
        key, sent = self._keys, self._sent
        for msg in messages:
            publish(key[msg.dst], encode(msg))
            sent[msg.dst] += 1
        self._ticks += 1
        self.last_t = now
        self.record(tick_record(now, self.core.telemetry(), late=late, ages=self.core.ages(now)))
        return True

    def missed(self, slots: int) -> None:
        self._missed += slots

    def event(self, t: float, what: str, **extra: Any) -> None:
        self.record({"k": "event", "t": t, "what": what, "agent": self.id, **extra})

    def restart(self, now: float, *, resume: bool, down_for: float = 0.0) -> None:
        if self.record_inputs:
            self.record({"k": "restart", "t": now, "resume": resume, "down_for": down_for})
        self.core.restart(now, resume=resume, down_for=down_for)

    def statistics(self) -> ShellStatistics:
        core = self.core.statistics()
        return ShellStatistics(dict(self._sent), dict(self._received), dict(self._rejected), self._ticks,
                               self._missed, core.stale, core.overwritten, core.expired, core.late_steps,
                               {src: dict(n) for src, n in self._rejected_from.items()})

    def stats_record(self, t: float | None = None, **extra: Any) -> dict[str, Any]:
        """The ``stats`` telemetry record (the fields of :class:`ShellStatistics`)."""
        return {"k": "stats", "t": self.last_t if t is None else t, **self.statistics()._asdict(), **extra}
