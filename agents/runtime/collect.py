"""``lftrack collect``: coordinate a run whose agents were started by someone else, then write the run directory.

For compose stacks and several machines: the agents (``lftrack agent``, started by Docker, systemd or
by hand) each write their telemetry file where they run, and stream it over Zenoh as they go
(:mod:`~lftrack.agents.runtime.telemetry_stream`). The collector waits for every liveliness token, hands out
``t0``, follows the run, rebuilds every agent's file byte for byte from the stream — fetching whatever it
missed from the agent's queryable afterwards, then releasing the agents that linger for it — and merges the
telemetry exactly as ``lftrack run`` does (:func:`lftrack.agents.runtime.results.write_distributed_run`). No
shared disk is needed; with ``--telemetry FOLDER`` it reads the files from a shared folder instead.

Agents may disappear and come back during the run (a crash and a restart, a partition longer than the
Zenoh lease). Every token change is recorded with its simulated time; an agent whose token reappears
after ``t0`` is sent the start message again, so a restarted ``lftrack agent`` (which waits for one)
resumes on the shared clock with a fresh state. A restarted agent appends a new segment to its telemetry
file, beginning with its ``start`` event; segments are read separately (a crash may leave a truncated
record in between) and only those of this run's ``t0`` are kept, so a reused volume does no harm.

An agent whose last segment has no closing ``stats`` record died (or never stopped) before the end: it is
marked with a ``died`` event (:mod:`lftrack.agents.runtime.deaths`) and the run directory is ``degraded``.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import shutil
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack

from lftrack.agents.analysis.metrics import TAIL_WINDOW_S
from lftrack.agents.rundir import RunDir, scenario_record
from lftrack.agents.runtime.coordinator import START_LEAD_S, START_REPEATS, Coordinator
from lftrack.agents.runtime.deaths import died_event, summary
from lftrack.agents.runtime.launch import interruptible
from lftrack.agents.runtime.results import write_distributed_run
from lftrack.agents.runtime.summary import LiveSummary
from lftrack.agents.runtime.telemetry_stream import StreamAssembler, fill_holes
from lftrack.scenarios import Scenario
from lftrack.transport import keys
from lftrack.transport.keys import control_key

__all__ = ["CollectOptions", "RejoiningCoordinator", "collect_to_dir", "read_segments", "tracking_errors",
           "tracks_within"]

_log = logging.getLogger("lftrack.collect")

#: A telemetry segment starts with the agent's ``start`` event; its packed head, after the map header.
_START_MARK = b"".join(msgpack.packb(v) for v in ("k", "event", "t", 0.0, "what", "start"))
SETTLE_S = 15.0  # wall seconds to wait after the end for every agent to stop (and flush its telemetry)
TOKEN_LOG_INTERVAL_S = 1.0  # wall seconds between two log lines about one agent's liveliness


@dataclass(frozen=True)
class CollectOptions:
    run: str
    telemetry: Path | None  # a shared folder the agents write <id>.telemetry into; None: over Zenoh
    out: Path  # the run directory
    speed: float | None = None  # default: the scenario's
    duration: float | None = None  # default: the scenario's
    presence_timeout: float = 60.0
    require_tracking: float | None = None  # bound on every follower's tail max |x_i - x0|; None: no check
    start_token: bytes | None = None  # the run's start token (LFTRACK_START_TOKEN): starts are signed with it


class RejoiningCoordinator(Coordinator):
    """A :class:`Coordinator` that logs token changes and re-sends the start to agents that come back."""

    def __init__(self, transport: Any, run: str, agents: list[str], *, speed: float, duration: float,
                 start_token: bytes | None = None) -> None:
        self.resent: list[dict[str, Any]] = []  # {"t", "agent"}: start re-sent after the agent reappeared
        self._pending: dict[str, int] = {}  # agent -> start messages still to send
        self._logged: dict[str, float] = {}  # agent -> monotonic time of its last logged token change
        self._quiet: Counter[str] = Counter()  # agent -> token changes not logged since
        super().__init__(transport, run, agents, speed=speed, duration=duration, start_token=start_token)

    def _on_token(self, key: str, alive: bool) -> None:
        before = len(self.events)
        super()._on_token(key, alive)
        if len(self.events) == before:
            return
        event = self.events[-1]
        t, agent = event["t"], event["agent"]
        now = time.monotonic()
        if now - self._logged.get(agent, -math.inf) >= TOKEN_LOG_INTERVAL_S:  # a flapping token: one line a second
            more = f" ({self._quiet[agent]} more changes since the last line)" if self._quiet[agent] else ""
            _log.info("%s %s%s%s", agent, event["what"], "" if t is None else f" at t = {t:.2f} s", more)
            self._logged[agent], self._quiet[agent] = now, 0
        else:
            self._quiet[agent] += 1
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
                payload = self.start_payload()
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


class TelemetryStreams:
    """Every agent's telemetry file rebuilt in ``folder`` from its chunks (one assembler per agent)."""

    def __init__(self, transport: Any, run: str, agents: list[str], folder: Path) -> None:
        self.transport, self.run = transport, run
        self.assemblers = {a: StreamAssembler(folder / f"{a}.telemetry") for a in agents}
        self.refused: Counter[str] = Counter()
        transport.subscribe(keys.telemetry_pattern(run), self._on_chunk)

    def _on_chunk(self, key: str, payload: bytes) -> None:
        assembler = self.assemblers.get(key.rsplit("/", 1)[-1])
        if assembler is None:
            self.refused["unknown_agent"] += 1
            return
        assembler.on_payload(payload)

    async def wait_ended(self, timeout: float) -> list[str]:
        """Until every agent sent its end chunk; returns those that did not."""
        deadline = time.monotonic() + timeout
        while (left := [a for a, s in self.assemblers.items() if not s.stats.ended]) and time.monotonic() < deadline:
            await asyncio.sleep(0.1)
        return left

    async def complete(self) -> None:
        """Fetch what is missing from each agent's queryable, then release the agents."""
        for agent, assembler in self.assemblers.items():
            await fill_holes(assembler, self.transport.fetch, keys.files_key(self.run, agent))
            if assembler.stats.missing_bytes or not assembler.stats.ended:
                _log.warning("%s: telemetry incomplete over zenoh: %d byte(s) missing%s", agent,
                             assembler.stats.missing_bytes, "" if assembler.stats.ended else ", no end seen")
        for _ in range(3):
            self.transport.reliable_publish(keys.release_key(self.run), b"released")
            await asyncio.sleep(0.05)

    def close(self) -> dict[str, Any]:
        for assembler in self.assemblers.values():
            assembler.close()
        return {"agents": {a: s.stats.as_dict() for a, s in self.assemblers.items()}, "refused": dict(self.refused)}


async def _coordinate(scenario: Scenario, opts: CollectOptions, zenoh_options: Any, *, speed: float,
                      duration: float, out: Path) -> dict[str, Any]:
    from lftrack.transport.zenoh_link import ZenohTransport

    transport = ZenohTransport.open(zenoh_options, asyncio.get_running_loop())
    streams = None if opts.telemetry is not None else TelemetryStreams(transport, opts.run, scenario.agent_ids,
                                                                       out / "agents")
    try:
        coordinator = RejoiningCoordinator(transport, opts.run, scenario.agent_ids, speed=speed, duration=duration,
                                           start_token=opts.start_token)
        coordinator.display = LiveSummary(opts.telemetry or out / "agents", scenario.agent_ids, duration,
                                          f"collect {opts.run}",
                                          rates={a: scenario.runtime.rate_of(a) for a in scenario.agent_ids},
                                          speed=speed, from_end=True)  # earlier runs' segments are not this run
        started = time.monotonic()
        await coordinator.wait_present(opts.presence_timeout)
        presence_s = time.monotonic() - started
        _log.info("all %d agents present after %.1f s; starting run %s", len(scenario.agent_ids), presence_s, opts.run)
        await coordinator.start_follow_rejoin()
        if streams is None:
            still = await coordinator.wait_stopped(SETTLE_S)
        else:
            still = await streams.wait_ended(SETTLE_S)
            await streams.complete()
        if still:
            _log.warning("agents %s did not stop within %g s after the end; reading their telemetry anyway",
                         still, SETTLE_S)
    finally:
        stream_stats = streams.close() if streams is not None else None
        transport.close()
    seen = {"presence_s": presence_s, "events": coordinator.events, "t0": coordinator.t0,
            "start_resent": coordinator.resent, "not_stopped": still, "events_dropped": coordinator.events_dropped,
            "signed": opts.start_token is not None}
    if stream_stats is not None:
        seen["telemetry_stream"] = stream_stats
    return seen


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


def _mark_unclean_ends(records: dict[str, list[dict[str, Any]]], segments: Mapping[str, list[dict[str, Any]]],
                       seen: Mapping[str, Any]) -> list[dict[str, Any]]:
    """A ``died`` event for every agent whose last segment has no closing stats record (appended to its records)."""
    deaths = []
    for agent, segs in segments.items():
        if segs and not segs[-1]["clean_end"]:
            lost = [e["t"] for e in seen["events"]
                    if e["agent"] == agent and e["what"] == "lost" and e["t"] is not None]
            reason = ("did not stop after the end" if agent in seen.get("not_stopped", [])
                      else "ended without its closing record (killed or crashed)")
            event = died_event(agent, records[agent], exit_code=None, reason=reason,
                               seen_lost_t=lost[-1] if lost else None)
            records[agent].append(event)
            deaths.append(event)
    return deaths


def collect_to_dir(scenario: Scenario, opts: CollectOptions, zenoh_options: Any) -> tuple[dict[str, Any], bool]:
    """``lftrack collect``: coordinate, merge, write the run directory. Returns the metrics and whether it passed."""
    speed = opts.speed or scenario.runtime.speed
    duration = opts.duration or scenario.duration
    out = Path(opts.out)
    with RunDir(out, "collect") as rundir:
        rundir.write_json("scenario.json", scenario_record(scenario))
        seen = asyncio.run(interruptible(_coordinate(scenario, opts, zenoh_options, speed=speed, duration=duration,
                                                     out=out)))
        folder = Path(opts.telemetry) if opts.telemetry is not None else out / "agents"
        records, segments = _load_telemetry(folder, scenario.agent_ids, seen["t0"])
        missing = sorted(set(scenario.agent_ids) - set(records))
        if missing:
            raise RuntimeError(f"no telemetry of this run (t0 = {seen['t0']}) from {missing} in {folder}")
        if folder.resolve() != (out / "agents").resolve():
            (out / "agents").mkdir(exist_ok=True)
            for agent in scenario.agent_ids:
                shutil.copyfile(folder / f"{agent}.telemetry", out / "agents" / f"{agent}.telemetry")
        deaths = _mark_unclean_ends(records, segments, seen)
        launcher = {**seen, "speed": speed, "run": opts.run, "outages": _outages(seen["events"], duration),
                    "segments": segments, "message_gaps": _message_gaps(records)}
        metrics = write_distributed_run(rundir, scenario, records, kind="collect", duration=duration, speed=speed,
                                        extra={"launcher": launcher, "deaths": deaths})
        if deaths:
            rundir.finish("degraded", f"agent(s) ended before the run did: {summary(deaths)}")
    errors = tracking_errors(metrics)
    metrics["tracking_per_follower"] = errors
    rundir.write_json("tracking.json", {"tail_s": metrics.get("tracking", {}).get("tail_window", TAIL_WINDOW_S),
                                        "bound": opts.require_tracking, "tail_max": errors})
    return metrics, tracks_within(errors, opts.require_tracking)
