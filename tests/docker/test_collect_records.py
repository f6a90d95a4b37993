"""``lftrack collect`` bookkeeping: telemetry segments of restarted agents, this run's records, outages."""

from __future__ import annotations

from pathlib import Path

import msgpack
import pytest

from lftrack.agents.cli import build_parser
from lftrack.agents.runtime.collect import _message_gaps, _of_run, _outages, read_segments
from lftrack.agents.runtime.telemetry import TelemetryWriter


def _segment(path: Path, t0: float, ticks: range, *, clean: bool) -> None:
    with TelemetryWriter(path) as w:
        w.write({"k": "event", "t": 0.0, "what": "start", "agent": "f3", "t0": t0, "duration": 60.0, "speed": 2.0})
        for k in ticks:
            w.write({"k": "tick", "t": k / 100, "late": 0.0, "v": {"x": [1.0]}, "age": {"f2": 0.01 * (k % 7)}})
        if clean:
            w.write({"k": "stats", "t": ticks[-1] / 100, "sent": {}, "received": {}, "rejected": {}})


def test_a_torn_record_between_two_starts_loses_nothing_of_the_second_segment(tmp_path: Path) -> None:
    path = tmp_path / "f3.telemetry"
    _segment(path, 100.0, range(0, 40), clean=False)
    tick = msgpack.packb({"k": "tick", "t": 0.4, "late": 0.0, "v": {"x": [2.0]}, "age": {}})
    with open(path, "ab") as f:
        f.write(tick[: len(tick) // 2])  # SIGKILL in the middle of a write
    _segment(path, 100.0, range(90, 120), clean=True)
    segments = read_segments(path)
    assert [len([r for r in s if r["k"] == "tick"]) for s in segments] == [40, 30]
    assert segments[1][-1]["k"] == "stats"


def test_only_segments_of_this_run_are_kept(tmp_path: Path) -> None:
    path = tmp_path / "f3.telemetry"
    _segment(path, 50.0, range(0, 10), clean=True)  # an earlier run on the same volume
    _segment(path, 100.0, range(0, 10), clean=False)
    _segment(path, 100.0, range(30, 40), clean=True)  # restarted, same t0
    kept = _of_run(read_segments(path), 100.0)
    assert len(kept) == 2 and all(s[0]["t0"] == 100.0 for s in kept)


def test_outages_pair_lost_with_alive_within_the_run() -> None:
    events = [{"t": None, "agent": "f1", "what": "alive"},
              {"t": 12.0, "agent": "f1", "what": "lost"},
              {"t": 20.5, "agent": "f1", "what": "alive"},
              {"t": 40.0, "agent": "f3", "what": "lost"},
              {"t": 60.01, "agent": "f1", "what": "lost"}]  # the end of the run
    assert _outages(events, 60.0) == {"f1": [{"lost": 12.0, "back": 20.5, "gap_s": 8.5}],
                                      "f3": [{"lost": 40.0, "back": None, "gap_s": 20.0}]}


def test_message_gaps_report_the_longest_silence_per_link() -> None:
    records = {"f2": [{"k": "tick", "t": 1.0, "age": {"f1": 0.01}}, {"k": "tick", "t": 9.0, "age": {"f1": 7.5}},
                      {"k": "event", "t": 9.5}, {"k": "tick", "t": 10.0, "age": {"f1": 0.02, "f3": 0.01}}]}
    assert _message_gaps(records) == {"f1->f2": {"max_age_s": 7.5, "at_t": 9.0},
                                      "f3->f2": {"max_age_s": 0.01, "at_t": 10.0}}


@pytest.mark.parametrize(("text", "value"), [("none", None), ("0.25", 0.25)])
def test_require_tracking_takes_a_bound_or_none(text: str, value: float | None) -> None:
    args = build_parser().parse_args(["collect", "--scenario", "paper-first-order", "--require-tracking", text])
    assert args.require_tracking == value
