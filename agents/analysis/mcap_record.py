"""``run.mcap``: a run's time series and fault events in MCAP, the file format Foxglove and rosbag2 open.

One channel per agent and signal, JSON messages with a declared JSON schema (what Foxglove reads without
plug-ins), message log time = simulated time in ns:

- ``/leader/x0``, ``/leader/v0``, ``/leader/u0`` and ``/<follower>/<signal>`` (``/f1/x``, ``/f2/d`` ...):
  ``{"t": s, "value": [one number per component]}``; a component that is not a finite number in
  ``timeseries.npz`` (NaN: the agent had no value yet, or the run diverged) is ``null``;
- other 1-D signals of the time series: ``/<signal>``, same message;
- ``/faults``: ``{"t": s, "what": "partition_start" | "partition_end" | "crash" | "outage" | "restart",
  "agent": str, "label": str}``, the events of ``meta["faults"]``;
- ``/faults/injected``: every fault the injector applied (virtual runs' ``fault_events.jsonl``: ``{"t", "kind",
  "link" | "agent" | "window", ...}``, a packet lost, delayed, reordered ...);
- ``/events``: every event the agents recorded in their telemetry (``{"t", "agent", "what", ...}``: start,
  fault, crash, restart, peer_lost, diverged ...);
- a metadata record ``lftrack`` with the run description (``meta``) as JSON.

Channels are written in time order; the file is written atomically next to ``timeseries.npz``.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Iterator, Mapping
from typing import Any

import numpy as np

from ._common import FOLLOWER_KEYS, LEADER_KEYS, atomic_open, follower_array, follower_ids, time_array, to_jsonable

__all__ = ["EVENTS_TOPIC", "FAULTS_TOPIC", "INJECTED_TOPIC", "SAMPLE_SCHEMA", "fault_events", "ns", "signal_topics",
           "write_mcap"]

FAULTS_TOPIC = "/faults"
INJECTED_TOPIC = "/faults/injected"
EVENTS_TOPIC = "/events"

SAMPLE_SCHEMA: dict[str, Any] = {
    "title": "lftrack.Sample", "type": "object",
    "description": "One sample of one agent's signal; null components were not finite numbers (NaN: no value yet).",
    "properties": {"t": {"type": "number", "description": "simulated time, s"},
                   "value": {"type": "array", "items": {"type": ["number", "null"]},
                             "description": "one entry per component (dim)"}},
    "required": ["t", "value"]}

FAULT_SCHEMA: dict[str, Any] = {
    "title": "lftrack.FaultEvent", "type": "object",
    "properties": {"t": {"type": "number", "description": "simulated time, s"},
                   "what": {"type": "string",
                            "enum": ["partition_start", "partition_end", "crash", "outage", "restart"]},
                   "agent": {"type": "string", "description": "the agent concerned, '' for a partition"},
                   "label": {"type": "string", "description": "which links a partition cuts, or the fault kind"}},
    "required": ["t", "what", "agent", "label"]}

INJECTED_SCHEMA: dict[str, Any] = {
    "title": "lftrack.InjectedFault", "type": "object",
    "properties": {"t": {"type": "number", "description": "simulated time, s"},
                   "kind": {"type": "string", "description": "lost, delayed, reordered, duplicated, crash ..."},
                   "link": {"type": "string", "description": "src->dst, for a message fault"},
                   "agent": {"type": "string", "description": "for a crash or restart"}},
    "required": ["t", "kind"], "additionalProperties": True}

EVENT_SCHEMA: dict[str, Any] = {
    "title": "lftrack.AgentEvent", "type": "object",
    "properties": {"t": {"type": "number", "description": "simulated time, s (the agent's clock)"},
                   "agent": {"type": "string"}, "what": {"type": "string"}},
    "required": ["t", "agent", "what"], "additionalProperties": True}


def ns(t: float) -> int:
    """Simulated seconds as MCAP nanoseconds (log time is unsigned: negative times are clamped to 0)."""
    return max(0, round(t * 1e9))


def signal_topics(ts: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Topic → ``(T, dim)`` values, for every signal of ``ts`` (followers split per agent)."""
    t = time_array(ts)
    out: dict[str, np.ndarray] = {}
    for key in (k for k in ts if k != "t"):
        raw = np.asarray(ts[key], dtype=float)
        if key in FOLLOWER_KEYS or (key not in LEADER_KEYS and raw.ndim == 3):
            a = follower_array(ts, key)
            for i, fid in enumerate(follower_ids(meta, a.shape[1])):
                out[f"/{fid}/{key}"] = a[:, i, :]
        elif raw.shape[:1] == t.shape and raw.ndim in (1, 2):
            out[f"/leader/{key}" if key in LEADER_KEYS else f"/{key}"] = raw.reshape(t.size, -1)
    return out


def fault_events(meta: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The timed events of ``meta["faults"]`` (partitions, crashes, outages), in time order."""
    faults = meta.get("faults") or {}
    events: list[dict[str, Any]] = []
    for p in faults.get("partitions", []):
        events += [{"t": float(p["start"]), "what": "partition_start", "agent": "", "label": str(p.get("label", ""))},
                   {"t": float(p["end"]), "what": "partition_end", "agent": "", "label": str(p.get("label", ""))}]
    for c in faults.get("crashes", []):
        kind = str(c.get("kind", "crash"))
        events.append({"t": float(c["start"]), "what": "outage" if kind == "outage" else "crash",
                       "agent": str(c["agent"]), "label": kind})
        if c.get("end") is not None:
            events.append({"t": float(c["end"]), "what": "restart", "agent": str(c["agent"]), "label": kind})
    return sorted((e for e in events if math.isfinite(e["t"])), key=lambda e: e["t"])


def _rows(values: np.ndarray) -> list[list[float | None]]:
    obj = values.astype(object)
    obj[~np.isfinite(values)] = None
    return obj.tolist()


def _messages(t: np.ndarray, topics: Mapping[str, np.ndarray], events: list[tuple[float, int, dict[str, Any]]],
              channel: Mapping[str, int]) -> Iterator[tuple[int, float, bytes]]:
    """``(channel id, t, payload)`` in time order (an event before the samples of its time)."""
    rows = {topic: _rows(v) for topic, v in topics.items()}
    k = 0
    for j, tj in enumerate(t.tolist()):
        while k < len(events) and events[k][0] <= tj:
            yield events[k][1], events[k][0], json.dumps(to_jsonable(events[k][2])).encode()
            k += 1
        for topic, r in rows.items():
            yield channel[topic], tj, json.dumps({"t": tj, "value": r[j]}).encode()
    for tm, cid, e in events[k:]:
        yield cid, tm, json.dumps(to_jsonable(e)).encode()


def _timed(events: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for e in events:
        t = e.get("t") if isinstance(e, Mapping) else None
        if isinstance(t, int | float) and math.isfinite(t):
            out.append(dict(e))
    return out


def write_mcap(path: str | os.PathLike[str], ts: Mapping[str, np.ndarray], meta: Mapping[str, Any],
               injected: Iterable[Mapping[str, Any]] = (), events: Iterable[Mapping[str, Any]] = ()) -> None:
    """Write ``ts``, the fault events of ``meta``, the ``injected`` faults (``fault_events.jsonl``) and the agents'
    ``events`` (telemetry event records with their ``agent``) as an MCAP file at ``path`` (see the module docstring)."""
    from mcap.writer import Writer

    t = time_array(ts)
    topics = signal_topics(ts, meta)
    with atomic_open(path, "wb") as fh:
        writer = Writer(fh)
        writer.start(profile="", library="lftrack")
        sample = writer.register_schema("lftrack.Sample", "jsonschema", json.dumps(SAMPLE_SCHEMA).encode())
        fault = writer.register_schema("lftrack.FaultEvent", "jsonschema", json.dumps(FAULT_SCHEMA).encode())
        channel = {topic: writer.register_channel(topic, "json", sample) for topic in topics}
        channel[FAULTS_TOPIC] = writer.register_channel(FAULTS_TOPIC, "json", fault)
        channel[INJECTED_TOPIC] = writer.register_channel(
            INJECTED_TOPIC, "json", writer.register_schema("lftrack.InjectedFault", "jsonschema",
                                                           json.dumps(INJECTED_SCHEMA).encode()))
        channel[EVENTS_TOPIC] = writer.register_channel(
            EVENTS_TOPIC, "json", writer.register_schema("lftrack.AgentEvent", "jsonschema",
                                                         json.dumps(EVENT_SCHEMA).encode()))
        timed = sorted([(e["t"], channel[FAULTS_TOPIC], e) for e in fault_events(meta)]
                       + [(float(e["t"]), channel[INJECTED_TOPIC], e) for e in _timed(injected)]
                       + [(float(e["t"]), channel[EVENTS_TOPIC], {k: v for k, v in e.items() if k != "k"})
                          for e in _timed(events)],
                       key=lambda item: item[0])
        seq: dict[int, int] = {}
        for cid, tm, payload in _messages(t, topics, timed, channel):
            seq[cid] = seq.get(cid, 0) + 1
            writer.add_message(cid, log_time=ns(tm), data=payload, publish_time=ns(tm), sequence=seq[cid])
        writer.add_metadata("lftrack", {"meta": json.dumps(to_jsonable(meta), default=str)})
        writer.finish()
