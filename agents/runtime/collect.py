"""``lftrack collect``: coordinate a run whose agents were started by someone else, then write the run directory.

For compose stacks and several machines: the agents (``lftrack agent``, started by Docker, systemd or
by hand) write telemetry into a folder the collector can read (a shared volume). The collector waits
for every liveliness token, hands out ``t0``, follows the run and merges the telemetry exactly as
``lftrack run`` does (:func:`lftrack.agents.runtime.results.write_distributed_run`).

Agents may disappear and come back during the run (a crash and a restart, a partition longer than the
Zenoh lease). Every token change is recorded with its simulated time; an agent whose token reappears
after ``t0`` is sent the start message again, so a restarted ``lftrack agent`` (which waits for one)
resumes on the shared clock with a fresh state. A restarted agent appends a new segment to its telemetry
file, beginning with its ``start`` event; segments are read separately (a crash may leave a truncated
record in between) and only those of this run's ``t0`` are kept, so a reused volume does no harm.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import shutil
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack

from lftrack.agents.analysis.metrics import TAIL_WINDOW_S
from lftrack.agents.rundir import RunDir, scenario_record
from lftrack.agents.runtime.coordinator import START_LEAD_S, START_REPEATS, Coordinator
from lftrack.agents.runtime.launch import interruptible
from lftrack.agents.runtime.results import write_distributed_run
from lftrack.agents.runtime.summary import LiveSummary
from lftrack.scenarios import Scenario
from lftrack.transport.keys import control_key
from lftrack.transport.wire import StartMessage, encode_start

__all__ = ["CollectOptions", "RejoiningCoordinator", "collect_to_dir", "read_segments", "tracking_errors",
           "tracks_within"]

_log = logging.getLogger("lftrack.collect")

#: A telemetry segment starts with the agent's ``start`` event; its packed head, after the map header.
_START_MARK = b"".join(msgpack.packb(v) for v in ("k", "event", "t", 0.0, "what", "start"))
SETTLE_S = 15.0  # wall seconds to wait after the end for every agent to stop (and flush its telemetry)


@dataclass(frozen=True)
class CollectOptions:
    run: str
    telemetry: Path  # the folder the agents write <id>.telemetry into
    out: Path  # the run directory
    speed: float | None = None  # default: the scenario's
    duration: float | None = None  # default: the scenario's
    presence_timeout: float = 60.0
    require_tracking: float | None = None  # bound on every follower's tail max |x_i - x0|; None: no check


class RejoiningCoordinator(Coordinator):
    """A :class:`Coordinator` that logs token changes and re-sends the start to agents that come back."""

    def __init__(self, transport: Any, run: str, agents: list[str], *, speed: float, duration: float) -> None:
        self.resent: list[dict[str, Any]] = []  # {"t", "agent"}: start re-sent after the agent reappeared
        self._pending: dict[str, int] = {}  # agent -> start messages still to send
        super().__init__(transport, run, agents, speed=speed, duration=duration)

    def _on_token(self, key: str, alive: bool) -> None:
        before = len(self.events)
        super()._on_token(key, alive)
        if len(self.events) == before:
            return
        event = self.events[-1]
        t = event["t"]
        _log.info("%s %s%s", event["agent"], event["what"], "" if t is None else f" at t = {t:.2f} s")
        if alive and t is not None and t < self.duration:  # back after the start was handed out
            self._pending[event["agent"]] = START_REPEATS

    async def _resend(self, follow: asyncio.Task[None]) -> None:
        """Until ``follow`` ends: send the start (with the run's ``t0``) to agents that reappeared."""
        announced = False
        while not follow.done():
            if self.t0 is not None and not announced:
                announced = True
                _log.info("run %s: t0 = %.6f, ends at t = %g s (wall %.3f)", self.run, self.t0, self.duration,
                          self.t0 + self.duration / self.speed)
            if self.t0 is not None and self._pending:
                payload = encode_start(StartMessage(self.t0, self.duration, self.speed))
                for agent, left in list(self._pending.items()):
                    if left == START_REPEATS:
                        self.resent.append({"t": self.speed * (time.time() - self.t0), "agent": agent})
                        _log.info("%s is back: start re-sent (t0 = %.3f)", agent, self.t0)
                    self.transport.reliable_publish(control_key(self.run), payload)
                    self._pending[agent] = left - 1
                    if left <= 1:
                        del self._pending[agent]
            await asyncio.sleep(START_LEAD_S / (START_REPEATS + 1))

    async def start_follow_rejoin(self) -> None:
        """:meth:`start_and_follow`, re-sending the start to every agent that reappears meanwhile."""
        async with asyncio.TaskGroup() as tg:
            follow = tg.create_task(self.start_and_follow())
            tg.create_task(self._resend(follow))

    async def wait_stopped(self, timeout: float) -> list[str]:
        """Until every agent's token went away after the end (it flushed its telemetry); returns the others."""
        deadline = time.monotonic() + timeout

        def running() -> list[str]:
            done = {e["agent"] for e in self.events if e["what"] == "lost" and (e["t"] or 0.0) >= self.duration}
            return sorted(set(self.agents) - done)

        while running() and time.monotonic() < deadline:
            await asyncio.sleep(0.1)
        return running()


def read_segments(path: Path) -> list[list[dict[str, Any]]]:
    """The records of a telemetry file, one list per segment (one per agent start), each decoded on its own."""
    data = Path(path).read_bytes()
    cuts = [0]
    pos = data.find(_START_MARK, 1)
    while pos > 0:
        if 0x80 <= data[pos - 1] <= 0x8F and pos - 1 > cuts[-1]:  # a fixmap header precedes the start event
            cuts.append(pos - 1)
        pos = data.find(_START_MARK, pos + 1)
    cuts.append(len(data))
    segments = []
    for a, b in itertools.pairwise(cuts):
        unpacker = msgpack.Unpacker(raw=False, strict_map_key=False)
        unpacker.feed(data[a:b])
        records: list[dict[str, Any]] = []
        # a record torn by a crash ends its segment (a truncated tail is simply not yielded)
        with contextlib.suppress(msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError):
            for rec in unpacker:
                if isinstance(rec, dict):
                    records.append(rec)
        if records:
            segments.append(records)
    return segments


def _of_run(segments: list[list[dict[str, Any]]], t0: float) -> list[list[dict[str, Any]]]:
    def t0_of(seg: list[dict[str, Any]]) -> float | None:
        head = seg[0]
        return head.get("t0") if head.get("k") == "event" and head.get("what") == "start" else None

    return [seg for seg in segments if t0_of(seg) is not None and abs(t0_of(seg) - t0) < 1e-6]


def _segment_summary(seg: list[dict[str, Any]]) -> dict[str, Any]:
    ticks = [r["t"] for r in seg if r.get("k") == "tick"]
    return {"t_first": ticks[0] if ticks else None, "t_last": ticks[-1] if ticks else None, "ticks": len(ticks),
            "clean_end": any(r.get("k") == "stats" for r in seg)}


def _outages(events: list[dict[str, Any]], duration: float) -> dict[str, list[dict[str, Any]]]:
    """Per agent: every stretch of the run its token was gone, ``{"lost", "back", "gap_s"}`` (simulated s)."""
    out: dict[str, list[dict[str, Any]]] = {}
    lost: dict[str, float] = {}
    for e in events:
        t, agent = e["t"], e["agent"]
        if t is None or t >= duration:  # before t0 (presence) or after the end (agents stopping)
            continue
        if e["what"] == "lost":
            lost.setdefault(agent, t)
        elif agent in lost:
            start = lost.pop(agent)
            out.setdefault(agent, []).append({"lost": start, "back": t, "gap_s": t - start})
    for agent, start in lost.items():
        out.setdefault(agent, []).append({"lost": start, "back": None, "gap_s": duration - start})
    return out


def _message_gaps(records: Mapping[str, list[dict[str, Any]]]) -> dict[str, dict[str, float]]:
    """Per link ``src->dst``: the largest age of ``src``'s value used by ``dst`` (the longest silence), and when."""
    gaps: dict[str, dict[str, float]] = {}
    for dst, recs in records.items():
        for r in recs:
            if r.get("k") != "tick":
                continue
            for src, age in r.get("age", {}).items():
                link = gaps.setdefault(f"{src}->{dst}", {"max_age_s": -1.0, "at_t": 0.0})
                if age > link["max_age_s"]:
                    link.update(max_age_s=float(age), at_t=float(r["t"]))
    return dict(sorted(gaps.items()))


def tracking_errors(metrics: Mapping[str, Any]) -> dict[str, float | None]:
    """Per follower: its tail max of ``|x_i - x0|`` (Euclidean), read from a run's metrics (None: no data there).

    ``metrics`` as returned by :func:`~lftrack.agents.runtime.results.write_distributed_run` or read from
    ``metrics.json`` (``tracking.tail_max_per_follower``: the tail window of every other tail value).
    """
    tracking = metrics.get("tracking")
    if tracking is None:  # no leader or no follower positions at all
        return {str(f): None for f in metrics.get("followers", [])}
    return {f: None if e is None or math.isnan(e) else float(e) for f, e in tracking["tail_max_per_follower"].items()}


def tracks_within(errors: Mapping[str, float | None], bound: float | None) -> bool:
    """``--require-tracking``: every follower has data in the tail window and its error is below ``bound``."""
    return bound is None or all(e is not None and e < bound for e in errors.values())


async def _coordinate(scenario: Scenario, opts: CollectOptions, zenoh_options: Any, *, speed: float,
                      duration: float) -> dict[str, Any]:
    from lftrack.transport.zenoh_link import ZenohTransport

    transport = ZenohTransport.open(zenoh_options, asyncio.get_running_loop())
    try:
        coordinator = RejoiningCoordinator(transport, opts.run, scenario.agent_ids, speed=speed, duration=duration)
        coordinator.display = LiveSummary(opts.telemetry, scenario.agent_ids, duration, f"collect {opts.run}",
                                          rates={a: scenario.runtime.rate_of(a) for a in scenario.agent_ids},
                                          speed=speed, from_end=True)  # earlier runs' segments are not this run
        started = time.monotonic()
        await coordinator.wait_present(opts.presence_timeout)
        presence_s = time.monotonic() - started
        _log.info("all %d agents present after %.1f s; starting run %s", len(scenario.agent_ids), presence_s, opts.run)
        await coordinator.start_follow_rejoin()
        still = await coordinator.wait_stopped(SETTLE_S)
        if still:
            _log.warning("agents %s did not stop within %g s after the end; reading their telemetry anyway",
                         still, SETTLE_S)
    finally:
        transport.close()
    return {"presence_s": presence_s, "events": coordinator.events, "t0": coordinator.t0,
            "start_resent": coordinator.resent, "not_stopped": still}


def _load_telemetry(folder: Path, agents: list[str], t0: float) -> tuple[dict[str, list[dict[str, Any]]],
                                                                         dict[str, list[dict[str, Any]]]]:
    records: dict[str, list[dict[str, Any]]] = {}
    summary: dict[str, list[dict[str, Any]]] = {}
    for agent in agents:
        path = folder / f"{agent}.telemetry"
        segments = _of_run(read_segments(path), t0) if path.exists() else []
        if segments:
            records[agent] = [r for seg in segments for r in seg]
            summary[agent] = [_segment_summary(seg) for seg in segments]
    return records, summary


def collect_to_dir(scenario: Scenario, opts: CollectOptions, zenoh_options: Any) -> tuple[dict[str, Any], bool]:
    """``lftrack collect``: coordinate, merge, write the run directory. Returns the metrics and whether it passed."""
    speed = opts.speed or scenario.runtime.speed
    duration = opts.duration or scenario.duration
    out = Path(opts.out)
    with RunDir(out, "collect") as rundir:
        rundir.write_json("scenario.json", scenario_record(scenario))
        seen = asyncio.run(interruptible(_coordinate(scenario, opts, zenoh_options, speed=speed, duration=duration)))
        records, segments = _load_telemetry(Path(opts.telemetry), scenario.agent_ids, seen["t0"])
        missing = sorted(set(scenario.agent_ids) - set(records))
        if missing:
            raise RuntimeError(f"no telemetry of this run (t0 = {seen['t0']}) from {missing} in {opts.telemetry}")
        if Path(opts.telemetry).resolve() != (out / "agents").resolve():
            (out / "agents").mkdir(exist_ok=True)
            for agent in scenario.agent_ids:
                shutil.copyfile(Path(opts.telemetry) / f"{agent}.telemetry", out / "agents" / f"{agent}.telemetry")
        launcher = {**seen, "speed": speed, "run": opts.run, "outages": _outages(seen["events"], duration),
                    "segments": segments, "message_gaps": _message_gaps(records)}
        metrics = write_distributed_run(rundir, scenario, records, kind="collect", duration=duration, speed=speed,
                                        extra={"launcher": launcher})
    errors = tracking_errors(metrics)
    metrics["tracking_per_follower"] = errors
    rundir.write_json("tracking.json", {"tail_s": metrics.get("tracking", {}).get("tail_window", TAIL_WINDOW_S),
                                        "bound": opts.require_tracking, "tail_max": errors})
    return metrics, tracks_within(errors, opts.require_tracking)
