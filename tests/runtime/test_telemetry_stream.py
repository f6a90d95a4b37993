"""Telemetry over Zenoh, the pure parts: an agent's file rebuilt byte for byte from chunks that were lost,
duplicated, reordered or never seen (a late collector), with the rest fetched from the file's server; a
restarted writer's rewrite; untrusted chunks refused and counted."""

from __future__ import annotations

import asyncio
import random
from collections.abc import Awaitable, Callable
from pathlib import Path

import msgpack
import pytest

from lftrack.agents.runtime.telemetry import TelemetryWriter, read_records
from lftrack.agents.runtime.telemetry_stream import (
    MAX_REPLY_BYTES,
    Chunk,
    ChunkPublisher,
    StreamAssembler,
    decode_chunk,
    encode_chunk,
    file_server,
    fill_holes,
)


def _write(path: Path, records: int, sent: list[bytes], *, seed: int = 0, chunk_bytes: int = 700,
           end: bool = True) -> tuple[int, int]:
    """``records`` tick-like records through a writer that streams every flush into ``sent``; returns the writer's
    ``(life, begins)``."""
    rng = random.Random(seed)
    clock = iter(range(10**9))
    publisher = ChunkPublisher(sent.append, chunk_bytes=chunk_bytes)
    with TelemetryWriter(path, flush_every=3, wall=lambda: float(next(clock)), on_flush=publisher) as writer:
        for k in range(records):
            writer.write({"k": "tick", "t": k * 0.01, "v": {"x": [rng.random()]}, "age": {"f2": 0.01}})
    if end:
        publisher.end(writer.offset, (writer.life, writer.begins))
    return writer.life, writer.begins


def _crash(path: Path, sent: list[bytes], *, t: float = 99.0) -> None:
    """A first life of 500 records that crashed halfway through writing one more, already streamed into ``sent``."""
    life, begins = _write(path, 500, sent, end=False)
    with open(path, "ab") as f:
        torn = msgpack.packb({"k": "tick", "t": t, "v": {"x": [1.0]}})[:9]
        f.write(torn)
    sent.append(encode_chunk(Chunk(path.stat().st_size - len(torn), torn, life=life, begins=begins)))


def _serve(path: Path, life: tuple[int, int] | None = None) -> Callable[[str, str, float], Awaitable[list[bytes]]]:
    answer = file_server(path, None if life is None else lambda: life)

    async def fetch(key: str, parameters: str, timeout: float) -> list[bytes]:
        reply = answer(parameters)
        return [] if reply is None else [reply]

    return fetch


def test_lost_duplicated_and_reordered_chunks_rebuild_the_file_exactly(tmp_path: Path) -> None:
    sent: list[bytes] = []
    life = _write(tmp_path / "agent.telemetry", 2000, sent)
    rng = random.Random(1)
    delivered = [c for c in sent if rng.random() > 0.3] + rng.sample(sent, 20)  # 30 % lost, 20 duplicates
    end = [c for c in delivered if decode_chunk(c).end]
    body = [c for c in delivered if not decode_chunk(c).end]
    rng.shuffle(body)
    copy = StreamAssembler(tmp_path / "copy.telemetry")
    for payload in body + end:
        copy.on_payload(payload)
    assert copy.holes() and copy.stats.duplicates > 0
    asyncio.run(fill_holes(copy, _serve(tmp_path / "agent.telemetry", life), "files/f1"))
    copy.close()
    assert (tmp_path / "copy.telemetry").read_bytes() == (tmp_path / "agent.telemetry").read_bytes()
    assert copy.stats.fetched_bytes > 0 and copy.stats.missing_bytes == 0


def test_a_collector_that_saw_nothing_fetches_it_all(tmp_path: Path) -> None:
    life = _write(tmp_path / "agent.telemetry", 30_000, [])  # > MAX_REPLY_BYTES: several queries
    assert (tmp_path / "agent.telemetry").stat().st_size > 2 * MAX_REPLY_BYTES
    copy = StreamAssembler(tmp_path / "copy.telemetry")
    asyncio.run(fill_holes(copy, _serve(tmp_path / "agent.telemetry", life), "files/f1"))
    copy.close()
    assert (tmp_path / "copy.telemetry").read_bytes() == (tmp_path / "agent.telemetry").read_bytes()


def test_a_restarted_writer_rewrites_its_torn_tail(tmp_path: Path) -> None:
    path, sent = tmp_path / "agent.telemetry", []
    _crash(path, sent)
    _write(path, 300, sent, seed=2)  # the restarted agent drops the torn tail and appends from there
    copy = StreamAssembler(tmp_path / "copy.telemetry")
    for payload in sent:
        copy.on_payload(payload)
    assert copy.holes() == []
    copy.close()
    assert (tmp_path / "copy.telemetry").read_bytes() == path.read_bytes()
    assert len(read_records(tmp_path / "copy.telemetry")) == 800


@pytest.mark.parametrize(("payload", "reason"), [
    (b"\xc1", "undecodable"),
    (msgpack.packb([1, 2]), "undecodable"),  # no arrays at all
    (msgpack.packb({"o": -1, "d": b""}), "malformed"),
    (msgpack.packb({"o": True, "d": b""}), "malformed"),
    (msgpack.packb({"o": 0, "d": "text"}), "malformed"),
    (msgpack.packb({"o": 0, "d": b"", "x": 1}), "malformed"),
    (msgpack.packb({"o": 0, "d": b"ab", "e": True}), "malformed"),
    (msgpack.packb({"o": 2**40, "d": b"ab"}), "malformed"),
    (msgpack.packb({"o": 0, "d": b"", "g": -1}), "malformed"),
    (msgpack.packb({"o": 0, "d": b"", "g": True}), "malformed"),
    (msgpack.packb({"o": 0, "d": b"", "l": 5}), "malformed"),  # where a life began, but no life
    (msgpack.packb({"o": 0, "d": b"\0" * (MAX_REPLY_BYTES + 300)}), "oversized"),
    (msgpack.packb({"o": 0, "d": b"\0" * (MAX_REPLY_BYTES + 1)}), "undecodable"),  # past max_bin_len
])
def test_a_bad_chunk_is_refused_and_counted(tmp_path: Path, payload: bytes, reason: str) -> None:
    copy = StreamAssembler(tmp_path / "copy.telemetry")
    copy.on_payload(payload)
    copy.close()
    assert dict(copy.stats.refused) == {reason: 1} and copy.stats.bytes == 0


def test_the_file_server_bounds_what_it_answers(tmp_path: Path) -> None:
    path = tmp_path / "f.telemetry"
    path.write_bytes(bytes(range(256)) * 4096)  # 1 MiB
    answer = file_server(path)
    whole = decode_chunk(answer("from=0;to=99999999"))
    assert len(whole.data) == MAX_REPLY_BYTES and whole.size == 1024 * 1024
    assert decode_chunk(answer("from=10;to=20")).data == bytes(range(10, 20))
    assert answer("from=x") is None and answer("from=5;to=1") is None and answer("from=-3") is None
    assert decode_chunk(answer("from=2000000")).data == b""  # past the end: empty, with the size
    assert file_server(tmp_path / "missing")("from=0") is None


def test_the_views_mirror_follows_a_restarted_writer_back(tmp_path: Path) -> None:
    """``lftrack view --run``'s mirror copied a crashed life's torn tail; the restarted agent rewrites from before
    it: the mirror cuts its copy there too (the view's tail sees it shrink), then appends the new life, so the
    view reads every record of both lives and nothing it cannot decode."""
    from types import SimpleNamespace

    from lftrack import scenarios
    from lftrack.agents.runtime.live import TelemetryTail
    from lftrack.agents.view.mirror import RunMirror

    path, sent = tmp_path / "agent.telemetry", []
    _crash(path, sent)
    first_life = len(sent)
    _write(path, 300, sent, seed=2)

    mirror = RunMirror(scenarios.load("paper-first-order"), "r1", tmp_path / "view")
    assembler = StreamAssembler(tmp_path / "stream.telemetry")
    mirror.streams = SimpleNamespace(assemblers={"f1": assembler})  # type: ignore[assignment]
    tail = TelemetryTail(tmp_path / "view" / "agents" / "f1.telemetry")
    records = []
    for payload in sent[:first_life]:
        assembler.on_payload(payload)
    mirror.copy_new()
    records += tail.poll()  # the torn record stays buffered in the tail, incomplete
    for payload in sent[first_life:]:
        assembler.on_payload(payload)
    for _ in range(2):  # the cut, then the new life
        mirror.copy_new()
        records += tail.poll()
    assembler.close()
    assert (tmp_path / "view" / "agents" / "f1.telemetry").read_bytes() == path.read_bytes()
    assert tail.refused == 0 and len(records) == 800


def test_the_views_mirror_never_splices_a_record_from_two_lives(tmp_path: Path) -> None:
    """The mirror holds a crashed life's torn tail; every chunk of the restarted writer is lost (its fresh mark
    too), and the mirror's fill asks from the torn end: the reply is the new life's bytes at that offset, and says
    where that life began, so the mirror cuts there instead of appending them to the torn record."""
    from types import SimpleNamespace

    from lftrack import scenarios
    from lftrack.agents.runtime.live import TelemetryTail
    from lftrack.agents.view.mirror import RunMirror

    path, sent = tmp_path / "agent.telemetry", []
    _crash(path, sent, t=50.0)
    new_life = _write(path, 300, [], seed=2)  # every chunk of the new life lost on the way

    mirror = RunMirror(scenarios.load("paper-first-order"), "r1", tmp_path / "view")
    assembler = StreamAssembler(tmp_path / "stream.telemetry")
    mirror.streams = SimpleNamespace(assemblers={"f1": assembler})  # type: ignore[assignment]
    tail = TelemetryTail(tmp_path / "view" / "agents" / "f1.telemetry")
    for payload in sent:
        assembler.on_payload(payload)
    mirror.copy_new()
    records = tail.poll()
    assert len(records) == 500
    for _ in range(3):  # fill rounds, each followed by a copy and a poll of the view's tail
        asyncio.run(mirror.fill(_serve(path, new_life)))
        mirror.copy_new()
        records += tail.poll()
    assembler.close()
    assert records == read_records(path) and tail.refused == 0
    assert (tmp_path / "view" / "agents" / "f1.telemetry").read_bytes() == path.read_bytes()


def test_a_late_chunk_of_a_crashed_life_is_refused(tmp_path: Path) -> None:
    path, first, second = tmp_path / "agent.telemetry", [], []
    _write(path, 200, first, end=False)
    life = _write(path, 200, second, seed=3)
    copy = StreamAssembler(tmp_path / "copy.telemetry")
    for payload in first[:5] + second + first[5:]:  # the rest of the first life arrives after the second began
        copy.on_payload(payload)
    assert copy.stats.refused["ended_life"] == len(first) - 5
    asyncio.run(fill_holes(copy, _serve(path, life), "files/f1"))  # what they held comes from the file
    copy.close()
    assert (tmp_path / "copy.telemetry").read_bytes() == path.read_bytes()


def test_a_copy_never_goes_back_to_an_earlier_life(tmp_path: Path) -> None:
    """Lives grow: a copy that follows the third writer refuses what comes late from the second (a chunk delayed
    in the network, a reply held while a fill round waited), and its fill stops rather than ask again."""
    path, lives = tmp_path / "agent.telemetry", [[], [], []]
    for k, sent in enumerate(lives):
        _write(path, 150, sent, seed=k, end=k == 2)
    third = StreamAssembler(tmp_path / "copy.telemetry")
    for payload in lives[0] + lives[2] + lives[1]:
        third.on_payload(payload)
    assert third.stats.refused["ended_life"] == len(lives[1])
    second = decode_chunk(lives[1][0])
    stale = _serve(path, (second.life, second.begins))  # the server as it answered during the second life
    asyncio.run(fill_holes(third, stale, "files/f1"))
    assert third.stats.refused["ended_life"] == len(lives[1]) + 1  # one reply refused, and no more asked
    assert third.holes() and third.life == decode_chunk(lives[2][0]).life
    third.close()
