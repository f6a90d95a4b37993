"""Follow a run while it goes: read the agents' telemetry files as they grow, keep each agent's latest state.

:class:`TelemetryTail` reads only the bytes added since the last poll (at most ``max_bytes`` per poll) and
yields the complete records; a record cut by the writer's buffer waits for its end, a restarted agent (which
cuts its crashed life's torn last record and appends from there) is followed from the end of the last whole
record, bytes that are not msgpack stop the tail and are counted. :class:`LiveRun` folds the records into
per-agent figures: ticks, ticks on time, the message age per sender, the last tracking error, the last event.
The live terminal summary (:mod:`~lftrack.agents.runtime.summary`) and the live view
(:mod:`lftrack.agents.view`) read it.
"""

from __future__ import annotations

import bisect
import math
import os
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

__all__ = ["LiveAgent", "LiveRun", "TelemetryTail"]

LEADER_HISTORY = 50_000  # leader ticks kept to interpolate x0 at a follower's time
MAX_RECORD_BYTES = 4 << 20  # a telemetry record larger than this is not one an agent wrote


class TelemetryTail:
    """The new complete records of one append-only telemetry file, poll by poll."""

    def __init__(self, path: Path, *, max_bytes: int = 1 << 20, from_end: bool = False) -> None:
        """``from_end``: start at the file's present end (only what is appended from now on)."""
        self.path, self.max_bytes = Path(path), max_bytes
        self.offset = 0  # bytes of the file read so far
        if from_end and self.path.exists():
            self.offset = self.path.stat().st_size
        self.refused = 0  # polls that found bytes that are not telemetry (the tail then stops)
        self._restart(self.offset)

    def _restart(self, offset: int) -> None:
        self.offset = self._records_end = offset  # _records_end: the end of the last complete record read
        self._partial = b""  # the bytes read after it: the start of a record the writer has not finished
        self._used = 0  # bytes of whole records the unpacker has returned
        self._unpacker = msgpack.Unpacker(raw=False, strict_map_key=False,
                                          max_buffer_size=MAX_RECORD_BYTES + (1 << 20))

    def poll(self) -> list[dict[str, Any]]:
        """The records completed since the last poll (``[]`` if the file is missing or has not grown).

        A writer that restarts (an agent's new life) cuts its torn last record and appends from there: the tail
        then reads again from the end of its last complete record, whether it saw the file shrink or only
        different bytes where the torn record was."""
        if self.refused:
            return []
        try:
            with open(self.path, "rb") as fh:
                size = os.fstat(fh.fileno()).st_size
                if size < self.offset or (self._partial and os.pread(fh.fileno(), len(self._partial),
                                                                      self._records_end) != self._partial):
                    self._restart(self._records_end if self._records_end <= size else size)
                if size == self.offset:
                    return []
                data = os.pread(fh.fileno(), min(size - self.offset, self.max_bytes), self.offset)
        except OSError:
            return []
        self.offset += len(data)
        out: list[dict[str, Any]] = []
        start, used = self._records_end - self._used, self._used  # the file offset the unpacker started at
        try:
            self._unpacker.feed(data)
            for rec in self._unpacker:
                used = self._unpacker.tell()  # after a whole record (past an unfinished one it is not)
                if isinstance(rec, dict):
                    out.append(rec)
        except (msgpack.BufferFull, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError,
                TypeError):
            self.refused += 1
            return out
        self._used, self._records_end = used, start + used
        waiting = self.offset - self._records_end  # bytes of an unfinished record, the end of what was read
        self._partial = b"" if not waiting else data[-waiting:] if waiting <= len(data) \
            else (self._partial + data)[-waiting:]
        return out


def _norm(v: Any) -> float | None:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        return None
    n = float(np.linalg.norm(a)) if a.size else math.nan
    return n if math.isfinite(n) else None


@dataclass
class LiveAgent:
    """What one agent's records said so far."""

    period_wall: float | None = None  # its nominal tick period in wall seconds (None: not known yet)
    ticks: int = 0
    on_time: int = 0  # ticks that started within half a period of their slot
    t: float | None = None  # simulated time of its last tick
    values: dict[str, list[float]] = field(default_factory=dict)  # its last tick's values
    ages: dict[str, float] = field(default_factory=dict)  # sender -> age of the value its last tick used, s
    error: float | None = None  # |x_i - x0| at its latest tick the leader's telemetry covers (followers)
    error_t: float | None = None  # the simulated time of that tick
    event: str = ""  # its last event ("fault lost", "diverged" ...), for the summary
    events: int = 0
    stopped: bool = False  # its stats record arrived (it ended)

    @property
    def on_time_fraction(self) -> float | None:
        return self.on_time / self.ticks if self.ticks and self.period_wall else None

    @property
    def max_age(self) -> float | None:
        return max(self.ages.values()) if self.ages else None


class LiveRun:
    """Per-agent :class:`LiveAgent` from their records; ``rates`` (Hz) and ``speed`` give the tick periods."""

    def __init__(self, agents: Iterable[str], *, rates: Mapping[str, float] | None = None,
                 speed: float | None = None) -> None:
        self.agents: dict[str, LiveAgent] = {a: LiveAgent() for a in agents}
        self.rates, self.speed = dict(rates or {}), speed
        self._lt: list[float] = []  # times of the leader's last LEADER_HISTORY ticks (increasing)
        self._lx: list[list[float]] = []  # its x0 at those times
        self.events: list[dict[str, Any]] = []  # every event record, with its agent
        self.refused = 0  # tick records whose values could not be read (wrong types or shapes)
        self._recent: dict[str, deque[tuple[float, Any]]] = {}  # follower -> (t, x) of its last ticks
        self._set_periods()

    def _set_periods(self) -> None:
        if self.speed:
            for a, live in self.agents.items():
                if a in self.rates and self.rates[a] > 0:
                    live.period_wall = 1.0 / self.rates[a] / self.speed

    @property
    def leader_end(self) -> float | None:
        """The simulated time of the leader's latest tick read so far."""
        return self._lt[-1] if self._lt else None

    def leader_x0(self, t: float) -> np.ndarray | None:
        """The leader's x0 at ``t``, interpolated between its recent ticks (None before them or well after)."""
        lt = self._lt
        if not lt or t < lt[0] - 1e-9:
            return None
        k = bisect.bisect_right(lt, t)
        if k == len(lt):
            return np.asarray(self._lx[-1]) if t - lt[-1] < 0.1 else None
        t0, t1 = lt[k - 1], lt[k]
        w = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
        return (1 - w) * np.asarray(self._lx[k - 1]) + w * np.asarray(self._lx[k])

    def update(self, agent: str, records: Iterable[Mapping[str, Any]]) -> None:
        """Fold ``agent``'s new records in: every tick is counted, the last one's values are kept."""
        live = self.agents.setdefault(agent, LiveAgent())
        last: Mapping[str, Any] | None = None
        for rec in records:
            kind, t = rec.get("k"), rec.get("t")
            if kind == "tick" and isinstance(t, int | float):
                live.ticks += 1
                late = rec.get("late", 0.0)
                if live.period_wall and isinstance(late, int | float) and late <= 0.5 * live.period_wall:
                    live.on_time += 1
                if agent == "leader":
                    self._guarded(self._leader_tick, float(t), rec)
                elif isinstance(rec.get("v"), Mapping) and "x" in rec["v"]:
                    self._recent.setdefault(agent, deque(maxlen=1024)).append((float(t), rec["v"]["x"]))
                last = rec
            elif kind == "event":
                speed = rec.get("speed")
                if rec.get("what") == "start" and isinstance(speed, int | float) and speed > 0:  # the run's own
                    self.speed = float(rec["speed"])
                    self._set_periods()
                live.events += 1
                if rec.get("what") != "start":  # every agent starts: its last other event says more
                    live.event = " ".join(str(rec.get(f, "")) for f in ("what", "kind", "link") if rec.get(f))[:60]
                self.events.append({**rec, "agent": agent})
            elif kind == "stats":
                live.stopped = True
        if last is not None:
            self._guarded(self._last_tick, agent, live, float(last["t"]), last)
        if agent != "leader":
            self._guarded(self._error, agent, live)

    def _guarded(self, step: Callable[..., None], *args: Any) -> None:
        try:
            step(*args)
        except (TypeError, ValueError, AttributeError):  # a record with values of the wrong shape or type
            self.refused += 1

    def _leader_tick(self, t: float, rec: Mapping[str, Any]) -> None:
        values = rec.get("v")
        if isinstance(values, Mapping) and "x0" in values and (not self._lt or t >= self._lt[-1]):
            x0 = np.asarray(values["x0"], dtype=float).ravel()
            self._lt.append(t)
            self._lx.append(x0.tolist())
            if len(self._lt) > 2 * LEADER_HISTORY:
                del self._lt[:-LEADER_HISTORY], self._lx[:-LEADER_HISTORY]

    def _last_tick(self, agent: str, live: LiveAgent, t: float, rec: Mapping[str, Any]) -> None:
        live.t = t
        values = rec.get("v")
        live.values = dict(values) if isinstance(values, Mapping) else {}
        ages = rec.get("age")
        live.ages = {str(k): float(v) for k, v in ages.items() if isinstance(v, int | float)} \
            if isinstance(ages, Mapping) else {}

    def _error(self, agent: str, live: LiveAgent) -> None:
        recent = self._recent.get(agent)
        if recent and self._lt:
            # the error at the follower's latest tick that the leader's telemetry covers (files flush at their pace)
            end = self._lt[-1]
            k = len(recent) - 1
            while k > 0 and recent[k][0] > end:
                k -= 1
            tx, xv = recent[k]
            x0 = self.leader_x0(tx)
            if x0 is not None:
                x = np.asarray(xv, dtype=float).ravel()
                live.error = _norm(x - x0) if x.shape == x0.shape else None
                live.error_t = tx
