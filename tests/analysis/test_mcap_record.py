"""``run.mcap`` round-trips: every sample of ``timeseries.npz`` is in it at the same time stamp, with the faults."""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

import lftrack
from lftrack.agents.analysis.mcap_record import EVENTS_TOPIC, FAULTS_TOPIC, INJECTED_TOPIC, ns, signal_topics
from lftrack.agents.analysis.timeseries_io import load_npz
from lftrack.agents.runtime.telemetry import read_records

pytestmark = pytest.mark.timeout(240)

FAULTS = {"seed": 3, "default": {"loss": 0.05},
          "partition": [{"start": 1.0, "end": 2.0, "links": [["leader", "f1"]]}],
          "crash": [{"agent": "f3", "at": 2.5, "restart": 3.5}]}


def read_mcap(path: Path) -> tuple[dict[str, list[tuple[int, dict[str, Any]]]], dict[str, str], dict[str, Any]]:
    """Per topic ``(log_time, message)``; topic → schema encoding; the ``lftrack`` metadata."""
    messages: dict[str, list[tuple[int, dict[str, Any]]]] = defaultdict(list)
    encodings: dict[str, str] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for schema, channel, message in reader.iter_messages():
            assert channel.message_encoding == "json" and schema is not None
            encodings[channel.topic] = schema.encoding
            messages[channel.topic].append((message.log_time, json.loads(message.data)))
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return messages, encodings, metadata


def lftrack_records(out: Path) -> dict[str, list[dict[str, Any]]]:
    return {p.stem: read_records(p) for p in (out / "agents").glob("*.telemetry")}


def check_round_trip(out: Path) -> dict[str, list[tuple[int, dict[str, Any]]]]:
    ts, meta = load_npz(out / "timeseries.npz")
    messages, encodings, metadata = read_mcap(out / "run.mcap")
    topics = signal_topics(ts, meta)
    assert set(topics) <= set(messages)
    assert {encodings[t] for t in messages} == {"jsonschema"}
    stamps = [ns(t) for t in ts["t"].tolist()]
    for topic, values in topics.items():
        got = messages[topic]
        assert [stamp for stamp, _ in got] == stamps, topic
        for (_, msg), row in zip(got, values.tolist(), strict=True):
            assert msg["value"] == [v if math.isfinite(v) else None for v in row], topic
    assert json.loads(metadata["lftrack"]["meta"])["followers"] == meta["followers"]
    return messages


def test_a_faulted_virtual_run_has_every_sample_and_every_fault_event(tmp_path: Path) -> None:
    out = tmp_path / "run"
    lftrack.run_virtual("paper-first-order", duration=4.0, faults=FAULTS, out=out)
    messages = check_round_trip(out)
    faults = [(stamp, m["what"], m["agent"]) for stamp, m in messages[FAULTS_TOPIC]]
    assert faults == [(ns(1.0), "partition_start", ""), (ns(2.0), "partition_end", ""), (ns(2.5), "crash", "f3"),
                      (ns(3.5), "restart", "f3")]
    injected = [json.loads(line) for line in (out / "fault_events.jsonl").read_text().splitlines()]
    assert any(e["kind"] == "lost" for e in injected)
    assert sorted((stamp, m["kind"]) for stamp, m in messages[INJECTED_TOPIC]) == sorted(
        (ns(e["t"]), e["kind"]) for e in injected)
    recorded = [(a, r) for a, recs in lftrack_records(out).items() for r in recs if r["k"] == "event"]
    assert sorted((stamp, m["agent"], m["what"]) for stamp, m in messages[EVENTS_TOPIC]) == sorted(
        (ns(r["t"]), a, r["what"]) for a, r in recorded)
    assert ("f3", "crash") in {(m["agent"], m["what"]) for _, m in messages[EVENTS_TOPIC]}


def test_a_simulated_run_in_the_plane_has_two_components_per_sample(tmp_path: Path) -> None:
    out = tmp_path / "sim"
    lftrack.simulate("plane-random-20", out=out, duration=2.0)
    messages = check_round_trip(out)
    assert {len(m["value"]) for _, m in messages["/f20/x"]} == {2}
    assert messages[FAULTS_TOPIC] == []


def test_non_finite_values_are_null_and_the_time_order_holds(tmp_path: Path) -> None:
    from lftrack.agents.analysis.mcap_record import write_mcap

    t = np.array([0.0, 0.5, 1.0])
    x = np.array([[[1.0], [np.nan]], [[2.0], [np.inf]], [[3.0], [4.0]]])
    write_mcap(tmp_path / "x.mcap", {"t": t, "x0": t[:, None], "x": x}, {"followers": ["a", "b"]},
               [{"t": 0.75, "kind": "lost", "link": "a->b"}, {"kind": "no time"}])
    messages, _, _ = read_mcap(tmp_path / "x.mcap")
    assert [m["value"] for _, m in messages["/b/x"]] == [[None], [None], [4.0]]
    assert [m["value"] for _, m in messages["/leader/x0"]] == [[0.0], [0.5], [1.0]]
    assert messages[INJECTED_TOPIC] == [(ns(0.75), {"t": 0.75, "kind": "lost", "link": "a->b"})]
    with open(tmp_path / "x.mcap", "rb") as fh:
        times = [m.log_time for _, _, m in make_reader(fh).iter_messages(log_time_order=False)]
    assert times == sorted(times)
