"""What a real-time run must satisfy at any CPU load: the checks of a distributed run without a timing bound.

A busy machine changes *when* agents tick and messages arrive, so it changes the trajectories; it must not
change whether the run is explained by its records. :func:`run_problems` checks a run directory for:

- the status the caller expects (``complete`` by default);
- **replay**: every agent's records re-executed from its inputs give its tick records to the bit
  (:mod:`lftrack.agents.runtime.replay`);
- **tick accounting**: every tick slot of an agent's life between its first and its last tick was either
  ticked or counted as missed (``stats.missed``), so a late agent is visible, never silently thinned out
  (a life that was killed took its count with it: only its replay is checked);
- **messages flow**: every follower heard from every neighbour it listens to, and kept at least
  ``min_delivery`` of what they sent it (the links' own loss, if the scenario injects any, is allowed for).
  Estimates travel with Zenoh's ``DROP`` congestion control, so a starved machine loses some: the default
  floor, a quarter, says that a link works, not how well (a compose run at load 10-11 on two cores kept 0.50 on
  f4->f3, its receiver killed and restarted; half was the floor before). A life killed before its ``stats``
  record counts the inputs it recorded.

An empty list means the run is sound. Tracking quality is a property of the algorithms: test it in virtual
time, where it is deterministic.
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from lftrack.agents.rundir import read_status
from lftrack.agents.runtime.replay import format_replay, replay_run, run_scenario_of
from lftrack.agents.runtime.telemetry import read_records
from lftrack.transport.errors import WireError
from lftrack.transport.faults import FaultModel
from lftrack.transport.wire import decode

__all__ = ["assert_sound", "run_problems", "tick_accounting"]


def _lives(records: Sequence[Mapping[str, Any]]) -> list[list[Mapping[str, Any]]]:
    """The records split at each (re)start: a new process (``start``) or a virtual agent back up (``restart``)."""
    lives: list[list[Mapping[str, Any]]] = []
    speed: Any = None
    for r in records:
        if r.get("k") == "event" and r.get("what") == "start":
            speed = r.get("speed")
            lives.append([])
        elif r.get("k") == "event" and r.get("what") == "restart" and lives:
            lives.append([{**lives[-1][0], **r, "speed": speed}])  # same clock as the life it resumes
        if lives:
            lives[-1].append(r)
    return lives


def tick_accounting(records: Sequence[Mapping[str, Any]], rate_hz: float) -> list[tuple[int, int, int, int]]:
    """Per process life that ended cleanly (it wrote its ``stats``): ``(ticked, missed, first slot, last slot)``;
    slots from each tick's time and lateness.

    A real tick at slot ``k`` (wall ``t0 + (k + phase) / (rate speed)``) woke ``late`` wall seconds after it, so
    its simulated time is ``t = offset + (k + phase) / rate + late * speed``:
    ``k = round((t - offset - late * speed) rate - phase)``.
    """
    out = []
    for life in _lives(records):
        start = life[0]
        speed, offset = start.get("speed"), float(start.get("offset") or 0.0)
        phase = float(start.get("phase") or 0.0)  # a hosted agent's shifted grid
        ticks = [r for r in life if r.get("k") == "tick"]
        if not ticks:
            continue
        lateness = 0.0 if speed is None else float(speed)  # virtual runs: no lateness, no speed
        slots = [round((float(r["t"]) - offset - float(r.get("late", 0.0)) * lateness) * rate_hz - phase)
                 for r in ticks]
        stats = [r for r in life if r.get("k") == "stats"]
        if not stats:
            continue  # killed: its count of missed slots died with it (what it flushed still replays)
        missed = sum(int(r.get("missed", 0)) for r in stats)
        out.append((len(ticks), missed, slots[0], slots[-1]))
    return out


def run_problems(run_dir: Path, *, state: str = "complete", min_delivery: float = 0.25,
                 replay: bool = True) -> list[str]:
    """Everything wrong with the run directory ``run_dir`` that no CPU load excuses (empty: sound)."""
    run_dir = Path(run_dir)
    problems: list[str] = []
    status = read_status(run_dir) or {"state": None, "detail": "no readable status.json"}
    if status.get("state") != state:
        problems.append(f"status is {status.get('state')!r} ({status.get('detail', '')}), expected {state!r}")
    scenario = run_scenario_of(run_dir)
    records = {a: read_records(p) for a in scenario.agent_ids
               if (p := run_dir / "agents" / f"{a}.telemetry").exists()}
    if replay:
        result = replay_run(run_dir)
        if not result.exact:
            problems.append("the run differs from its replay:\n" + format_replay(result))
    for agent, recs in records.items():
        for ticked, missed, first, last in tick_accounting(recs, scenario.runtime.rate_of(agent)):
            span = last - first + 1
            if ticked + missed < span - 1:  # one slot of slack: a jittered tick can round to its neighbour
                problems.append(f"{agent}: {span} tick slots from {first} to {last}, but only {ticked} ticked "
                                f"and {missed} counted missed")
    loss = scenario.faults
    g = scenario.graph
    for i, fid in enumerate(g.ids):
        senders = [g.ids[j] for j in g.neighbours(i)] + (["leader"] if g.b[i] > 0 else [])
        received = _received(records.get(fid, []))
        for src in senders:
            sent = _summed(records.get(src, []), "sent").get(fid, 0)
            kept = received.get(src, 0)
            allowed = min_delivery * (1.0 - _mean_loss(loss, src, fid))
            if sent and kept < allowed * sent:
                problems.append(f"{src}->{fid}: {fid} kept {kept} of {sent} messages (< {allowed:.2f})")
            elif not kept:
                problems.append(f"{src}->{fid}: no message arrived")
    return problems


def _received(records: Sequence[Mapping[str, Any]]) -> dict[str, int]:
    """Messages an agent kept, per sender: each process life's ``stats``; a life killed before writing one counts
    the inputs it recorded (``rx``: handed to its core after every check), else it is not counted."""
    total: dict[str, int] = {}
    lives: list[list[Mapping[str, Any]]] = []
    for r in records:  # process lives only (a virtual restart's life shares the one stats record at the end)
        if (r.get("k") == "event" and r.get("what") == "start") or not lives:
            lives.append([])
        lives[-1].append(r)
    for life in lives:
        if any(r.get("k") == "stats" for r in life):
            counts = _summed(life, "received")
        else:
            counts = {}
            for r in life:
                if r.get("k") == "rx":
                    with contextlib.suppress(WireError, TypeError):
                        src = decode(r["p"]).src
                        counts[src] = counts.get(src, 0) + 1
        for src, n in counts.items():
            total[src] = total.get(src, 0) + n
    return total


def _summed(records: Sequence[Mapping[str, Any]], name: str) -> dict[str, int]:
    total: dict[str, int] = {}
    for r in records:
        if r.get("k") == "stats":
            for key, n in r.get(name, {}).items():
                total[key] = total.get(key, 0) + int(n)
    return total


def _mean_loss(model: FaultModel, src: str, dst: str) -> float:
    """The configured mean loss of a link (0 without faults); a partition or crash is not loss: ask for less."""
    return float(model.link(src, dst).loss.mean_loss)


def assert_sound(run_dir: Path, **kw: Any) -> None:
    """``assert run_problems(run_dir) == []`` with the problems in the message."""
    problems = run_problems(run_dir, **kw)
    assert not problems, "\n".join(problems)
