"""The live terminal summary: the incremental telemetry reader and the per-agent lines."""

from __future__ import annotations

import io
from pathlib import Path

import msgpack
import pytest

from lftrack.agents.runtime.live import LiveRun, TelemetryTail
from lftrack.agents.runtime.summary import LiveSummary, agent_line, plain_line
from lftrack.agents.runtime.telemetry import TelemetryWriter, tick_record


def pack(rec: dict) -> bytes:
    return msgpack.packb(rec, use_bin_type=True)


def tick(t: float, x: float, *, late: float = 0.0, ages: dict[str, float] | None = None, key: str = "x") -> dict:
    return tick_record(t, {key: [x]}, late=late, ages=ages)


def test_the_tail_reads_only_new_bytes_and_waits_for_a_cut_record(tmp_path: Path) -> None:
    path = tmp_path / "f1.telemetry"
    tail = TelemetryTail(path, max_bytes=1 << 20)
    assert tail.poll() == []  # no file yet
    first, second = pack(tick(0.0, 1.0)), pack(tick(0.1, 2.0))
    path.write_bytes(first + second[:5])  # the writer's buffer cut the second record
    assert [r["t"] for r in tail.poll()] == [0.0]
    assert tail.offset == len(first) + 5
    assert tail.poll() == []
    with open(path, "ab") as fh:
        fh.write(second[5:])
    assert [r["t"] for r in tail.poll()] == [0.1]
    assert tail.offset == path.stat().st_size


def test_the_tail_reads_at_most_max_bytes_per_poll(tmp_path: Path) -> None:
    path = tmp_path / "f1.telemetry"
    with TelemetryWriter(path) as writer:
        for k in range(200):
            writer.write(tick(k * 0.01, float(k)))
    tail = TelemetryTail(path, max_bytes=256)
    seen, polls = [], 0
    while tail.offset < path.stat().st_size:
        before = tail.offset
        seen += tail.poll()
        assert tail.offset - before <= 256
        polls += 1
    assert [r["v"]["x"] for r in seen] == [[float(k)] for k in range(200)]
    assert polls > 1


def test_the_tail_follows_a_truncated_file_and_stops_at_garbage(tmp_path: Path) -> None:
    path = tmp_path / "f1.telemetry"
    record = pack(tick(0.0, 1.0))
    path.write_bytes(record + record[:4])
    tail = TelemetryTail(path)
    assert len(tail.poll()) == 1
    path.write_bytes(record)  # a restarted agent dropped the partial tail
    assert tail.poll() == []
    with open(path, "ab") as fh:
        fh.write(pack(tick(1.0, 3.0)))
    assert [r["t"] for r in tail.poll()] == [1.0]
    with open(path, "ab") as fh:
        fh.write(b"\xc1" * 16)  # never valid msgpack
    assert tail.poll() == [] and tail.refused == 1
    assert TelemetryTail(path, from_end=True).poll() == []


def test_the_tail_follows_a_restarted_writer_that_appended_past_its_old_end(tmp_path: Path) -> None:
    """The restarted writer cut the torn record and wrote more than its length before the tail looked again: the
    file never looked shorter, only different where the torn record was. The tail reads on from the end of its
    last complete record (before: from its old end, in the middle of a record, and stopped there as garbage)."""
    path = tmp_path / "f1.telemetry"
    first, torn = pack(tick(0.0, 1.0)), pack(tick(0.1, 2.0))[:14]  # past the bytes all ticks begin with
    path.write_bytes(first + torn)
    tail = TelemetryTail(path)
    assert [r["t"] for r in tail.poll()] == [0.0]
    path.write_bytes(first + b"".join(pack(tick(1.0 + k, 3.0)) for k in range(3)))  # the new life
    assert [r["t"] for r in tail.poll()] == [1.0, 2.0, 3.0] and tail.refused == 0
    assert tail.offset == path.stat().st_size


def test_live_run_counts_ticks_on_time_ages_and_the_tracking_error() -> None:
    run = LiveRun(["leader", "f1"], rates={"leader": 10.0, "f1": 10.0}, speed=1.0)  # period 0.1 s: on time <= 0.05
    run.update("leader", [tick(t, 2.0 * t, key="x0") for t in (0.0, 0.1, 0.2)])
    run.update("f1", [tick(0.1, 0.5, late=0.01, ages={"leader": 0.02}),
                      tick(0.15, 0.0, late=0.2, ages={"leader": 0.07}),
                      {"k": "event", "t": 0.15, "what": "fault", "kind": "lost", "link": "leader->f1"}])
    f1 = run.agents["f1"]
    assert (f1.ticks, f1.on_time, f1.on_time_fraction) == (2, 1, 0.5)
    assert f1.max_age == 0.07
    assert f1.error == pytest.approx(0.3)  # x0(0.15) = 0.3 interpolated from the leader's ticks
    assert f1.event == "fault lost leader->f1"
    line = agent_line("f1", f1)
    for part in ("t=  0.15", "ticks      2", "on time  50.0%", "age max    70ms", "|x-x0|      0.3", "fault lost"):
        assert part in line, (part, line)
    assert plain_line(run) == "leader 3/100.0% | f1 2/50.0% 70ms e=0.3"
    run.update("f1", [tick(0.5, 9.0)])  # ahead of the leader's telemetry: the error stays at its latest covered tick
    assert (f1.t, f1.error_t, f1.error) == (0.5, 0.15, pytest.approx(0.3))
    run.update("leader", [tick(0.5, 1.0, key="x0")])
    run.update("f1", [])
    assert (f1.error_t, f1.error) == (0.5, pytest.approx(8.0))


def test_live_run_counts_records_it_cannot_read() -> None:
    run = LiveRun(["leader", "f1"])
    run.update("leader", [{"k": "tick", "t": 0.0, "v": {"x0": ["a"]}}, {"k": "tick", "t": "x"}])
    run.update("leader", [tick(0.0, 0.0, key="x0")])
    run.update("f1", [{"k": "tick", "t": 0.0, "v": {"x": [[1.0], 2.0]}, "age": {"leader": "old"}}])
    assert run.refused == 2 and run.agents["leader"].ticks == 2 and run.agents["f1"].ticks == 1
    assert run.agents["f1"].ages == {} and run.agents["f1"].error is None


def test_without_a_known_rate_on_time_is_unknown_until_the_start_event_gives_the_speed() -> None:
    run = LiveRun(["f1"], rates={"f1": 10.0})
    run.update("f1", [tick(0.0, 1.0)])
    assert run.agents["f1"].on_time_fraction is None
    run.update("f1", [{"k": "event", "t": 0.0, "what": "start", "speed": 2.0}, tick(0.1, 1.0, late=0.01)])
    assert run.agents["f1"].period_wall == pytest.approx(0.05)
    assert run.agents["f1"].on_time == 1


def test_the_summary_redraws_in_place_on_a_terminal_and_writes_plain_lines_otherwise(tmp_path: Path) -> None:
    with TelemetryWriter(tmp_path / "leader.telemetry") as w:
        w.write(tick(0.0, 0.0, key="x0"))
    with TelemetryWriter(tmp_path / "f1.telemetry") as w:
        w.write(tick(0.0, 1.0))
    screen = io.StringIO()
    summary = LiveSummary(tmp_path, ["f1", "leader"], 10.0, "run r", stream=screen, tty=True, every=0.0,
                          enabled=True)
    summary.update(1.0)
    summary.update(2.0)
    summary.close()
    text = screen.getvalue()
    assert text.count("\x1b[3F") == 2  # header + 2 agents, redrawn twice over the first block
    assert text.split("\n")[1].startswith("\x1b[2Kleader")  # the leader first
    plain = io.StringIO()
    summary = LiveSummary(tmp_path, ["leader", "f1"], 10.0, "run r", stream=plain, tty=False, every_plain=3600,
                          enabled=True)
    for done in (1.0, 2.0, 3.0):
        summary.update(done)
    summary.close()
    lines = plain.getvalue().splitlines()
    assert len(lines) == 2  # the first update, then close: at most one line per every_plain seconds
    assert lines[0] == "run r t=1.0/10s leader 1/- | f1 1/- e=1"
    assert "\x1b" not in plain.getvalue()
