"""Telemetry over Zenoh: each agent's append-only telemetry file, replicated to the collector by byte range.

The agent's local file stays the crash-safe original (:class:`~lftrack.agents.runtime.telemetry.TelemetryWriter`).
Every flush also goes out as chunks ``{"o": offset, "d": bytes, "f": fresh, "g": life}`` on
:func:`~lftrack.transport.keys.telemetry_key` (bulk QoS: dropped under congestion, never blocking the agent),
and the agent answers queries for any byte range of its file on :func:`~lftrack.transport.keys.files_key`
(``from=A;to=B``, replies bounded to :data:`MAX_REPLY_BYTES`, carrying the file's current size and the writer's
life and where it began, ``"l"``). At its end it sends ``{"o": size, "d": b"", "e": true}``.

A *life* is one writer of the file (an agent restarted after a crash is a new one: it cuts its torn last record
and appends from there), named by an id that grows from one life to the next
(:func:`~lftrack.agents.runtime.telemetry.new_life`). Every chunk and reply says its life and where that life
began (``"g"``, ``"l"``); a copy that meets a later life forgets what it had from where that life began, so that
no record is spliced from the bytes of two lives (a torn record of the old one, the rest from the new), and
refuses what comes late from an earlier one.

The collector writes each agent's chunks at their offsets into its own copy of the file
(:class:`StreamAssembler`), so the copy is byte-identical to the original however chunks were lost, duplicated
or reordered; what it missed — chunks dropped, a stretch it was cut off for, a start it joined late — it
fetches from the agent's queryable afterwards (:func:`fill_holes`), counting all of it. Every chunk is
untrusted: sizes, offsets and types are bounded and checked, and a refused chunk is counted by reason.
"""

from __future__ import annotations

import bisect
import logging
import os
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import msgpack

__all__ = ["CHUNK_BYTES", "MAX_FILE_BYTES", "MAX_REPLY_BYTES", "Chunk", "ChunkPublisher", "StreamAssembler",
           "StreamStatistics", "decode_chunk", "encode_chunk", "file_server", "fill_holes"]

_log = logging.getLogger("lftrack.telemetry")

CHUNK_BYTES = 48 * 1024  # largest chunk an agent publishes
MAX_REPLY_BYTES = 512 * 1024  # largest byte range one query reply carries
MAX_FILE_BYTES = 8 * 1024**3  # offsets beyond this are refused (a 60 s run at 200 Hz is ~10 MB)


class Chunk(NamedTuple):
    offset: int
    data: bytes
    fresh: bool = False  # nothing at or after ``offset`` is valid but what follows (a restarted writer)
    end: bool = False  # the file is complete: its size is ``offset`` (``data`` is empty)
    size: int | None = None  # in a query reply: the file's size when it answered
    life: int | None = None  # the writer life whose bytes these are (None: not said)
    begins: int | None = None  # the offset that life began at


class ChunkError(ValueError):
    """A chunk that is not one (the reason is the message)."""


def encode_chunk(chunk: Chunk) -> bytes:
    body: dict[str, Any] = {"o": chunk.offset, "d": chunk.data}
    if chunk.fresh:
        body["f"] = True
    if chunk.end:
        body["e"] = True
    if chunk.size is not None:
        body["s"] = chunk.size
    if chunk.life is not None:
        body["g"] = chunk.life
    if chunk.begins is not None:
        body["l"] = chunk.begins
    return msgpack.packb(body, use_bin_type=True)


def decode_chunk(payload: bytes, *, max_data: int = MAX_REPLY_BYTES) -> Chunk:
    """Parse and check a chunk; raise :class:`ChunkError` with the reason."""
    if len(payload) > max_data + 256:
        raise ChunkError("oversized")
    try:
        body = msgpack.unpackb(payload, raw=False, max_bin_len=max_data, max_str_len=64, max_array_len=0,
                               max_map_len=8)
    except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
        raise ChunkError("undecodable") from exc
    if not isinstance(body, dict) or set(body) - {"o", "d", "f", "e", "s", "g", "l"}:
        raise ChunkError("malformed")
    offset, data, size = body.get("o"), body.get("d"), body.get("s")
    if type(offset) is not int or not 0 <= offset <= MAX_FILE_BYTES or not isinstance(data, bytes):
        raise ChunkError("malformed")
    if offset + len(data) > MAX_FILE_BYTES or (size is not None and (type(size) is not int
                                                                       or not 0 <= size <= MAX_FILE_BYTES)):
        raise ChunkError("out_of_range")
    fresh, end = body.get("f", False), body.get("e", False)
    if type(fresh) is not bool or type(end) is not bool or (end and data):
        raise ChunkError("malformed")
    life, begins = body.get("g"), body.get("l")
    if life is not None and (type(life) is not int or not 0 <= life < 2**63):
        raise ChunkError("malformed")
    if begins is not None and (type(begins) is not int or not 0 <= begins <= MAX_FILE_BYTES or life is None):
        raise ChunkError("malformed")
    return Chunk(offset, data, fresh, end, size, life, begins)


class ChunkPublisher:
    """The agent side: ``TelemetryWriter(on_flush=ChunkPublisher(publish))`` sends every flushed range."""

    def __init__(self, publish: Callable[[bytes], None], chunk_bytes: int = CHUNK_BYTES) -> None:
        self.publish, self.chunk_bytes = publish, chunk_bytes
        self.chunks = self.failed = 0

    def __call__(self, offset: int, data: bytes, fresh: bool, life: tuple[int, int] | None = None) -> None:
        """``life``: the writer's ``(life, begins)``, carried by every chunk."""
        life_id, begins = life if life is not None else (None, None)
        pieces = [data[k:k + self.chunk_bytes] for k in range(0, len(data), self.chunk_bytes)] or [b""]
        for k, piece in enumerate(pieces):
            self._send(Chunk(offset + k * self.chunk_bytes, piece, fresh and k == 0, life=life_id, begins=begins))

    def end(self, size: int, life: tuple[int, int] | None = None) -> None:
        life_id, begins = life if life is not None else (None, None)
        self._send(Chunk(size, b"", end=True, life=life_id, begins=begins))

    def _send(self, chunk: Chunk) -> None:
        try:
            self.publish(encode_chunk(chunk))
            self.chunks += 1
        except Exception as exc:  # a broken session must not stop the agent: the file has it all
            self.failed += 1
            _log.debug("telemetry chunk not sent: %s", exc)


def file_server(path: Path, life: Callable[[], tuple[int, int]] | None = None) -> Callable[[str], bytes | None]:
    """The answer of an agent's files queryable: ``from=A;to=B`` -> that range of ``path`` (bounded), with
    ``life()``: the writer's life and the offset it began at (:attr:`TelemetryWriter.life`, ``.begins``)."""

    def answer(parameters: str) -> bytes | None:
        args = dict(p.partition("=")[::2] for p in parameters.split(";") if p)
        try:
            start = int(args.get("from", "0"))
            stop = int(args.get("to", str(start + MAX_REPLY_BYTES)))
        except ValueError:
            return None
        if not 0 <= start <= stop or start > MAX_FILE_BYTES:
            return None
        try:
            with open(path, "rb") as f:
                size = os.fstat(f.fileno()).st_size
                f.seek(min(start, size))
                data = f.read(max(0, min(stop, size, start + MAX_REPLY_BYTES) - start))
        except OSError:
            return None
        life_id, begins = life() if life is not None else (None, None)
        return encode_chunk(Chunk(start, data, size=size, life=life_id, begins=begins))

    return answer


@dataclass
class StreamStatistics:
    chunks: int = 0  # chunks written
    bytes: int = 0
    duplicates: int = 0  # chunks whose bytes were all there already
    refused: Counter[str] | None = None  # by reason
    fetched_bytes: int = 0  # bytes filled from the agent's queryable afterwards
    missing_bytes: int = 0  # bytes still missing at the end (an agent that died before it could be asked)
    ended: bool = False

    def as_dict(self) -> dict[str, Any]:
        return {"chunks": self.chunks, "bytes": self.bytes, "duplicates": self.duplicates,
                "refused": dict(self.refused or {}), "fetched_bytes": self.fetched_bytes,
                "missing_bytes": self.missing_bytes, "ended": self.ended}


class StreamAssembler:
    """The collector side for one agent: chunks written at their offsets into ``path``, holes tracked."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "w+b")  # noqa: SIM115 (owned until close)
        self._starts: list[int] = []  # covered byte ranges [start, end), sorted, disjoint, not touching
        self._ends: list[int] = []
        self.size: int | None = None  # known once the end chunk (or a reply) said so
        self.stats = StreamStatistics(refused=Counter())
        self._rewritten: int | None = None  # the lowest offset a restarted writer rewrote from, until taken
        self.life: int | None = None  # the writer life whose bytes the copy holds (None: no chunk said yet)

    def on_payload(self, payload: bytes) -> None:
        try:
            chunk = decode_chunk(payload, max_data=MAX_REPLY_BYTES)
        except ChunkError as exc:
            self.stats.refused[str(exc)] += 1  # type: ignore[index]
            return
        self.add(chunk)

    def add(self, chunk: Chunk) -> bool:
        """Take ``chunk`` into the copy; False if it was refused (and counted)."""
        if chunk.life is None and self.life is not None:
            self.stats.refused["no_life"] += 1  # type: ignore[index]  # every writer says its life
            return False
        if chunk.life is not None and chunk.life != self.life:
            if not self._enter(chunk):
                return False
        elif chunk.fresh and chunk.life is None:  # a writer that does not say its life: fresh is all there is
            self._clip(chunk.offset)
        if chunk.end:
            self.size = chunk.offset
            self.stats.ended = True
            self._clip(chunk.offset)
            self._file.truncate(chunk.offset)
            return True
        if not chunk.data:
            return True
        start, end = chunk.offset, chunk.offset + len(chunk.data)
        if self.covered(start, end):
            self.stats.duplicates += 1
            return True
        self._file.seek(start)
        self._file.write(chunk.data)
        self._cover(start, end)
        self.stats.chunks += 1
        self.stats.bytes += len(chunk.data)
        return True

    def _enter(self, chunk: Chunk) -> bool:
        """A chunk of another life than the copy's: the copy follows a later life (forgetting what it had from
        where that life began) or the first one it meets; False: the chunk is refused."""
        assert chunk.life is not None
        if self.life is not None:
            if chunk.life < self.life:
                self.stats.refused["ended_life"] += 1  # type: ignore[index]  # late, from a crashed writer
                return False
            begins = chunk.offset if chunk.fresh else chunk.begins
            if begins is None:
                self.stats.refused["life_start_unknown"] += 1  # type: ignore[index]
                return False
            self._clip(begins)
        self.life = chunk.life
        return True

    def covered(self, start: int, end: int) -> bool:
        k = bisect.bisect_right(self._starts, start) - 1
        return k >= 0 and self._ends[k] >= end

    def _cover(self, start: int, end: int) -> None:
        lo = bisect.bisect_left(self._ends, start)  # first range that ends at or after start
        hi = bisect.bisect_right(self._starts, end)  # ranges from lo to hi touch [start, end)
        if lo < hi:
            start, end = min(start, self._starts[lo]), max(end, self._ends[hi - 1])
        self._starts[lo:hi], self._ends[lo:hi] = [start], [end]

    def take_rewritten(self) -> int | None:
        """The lowest offset a restarted writer rewrote from since the last call (``None``: no rewrite): bytes
        read from the copy at or after it before are not the file's any more."""
        offset, self._rewritten = self._rewritten, None
        return offset

    def _clip(self, offset: int) -> None:
        """Forget everything at or after ``offset`` (a restarted writer rewrites from there)."""
        if self._ends and self._ends[-1] > offset:
            self._rewritten = offset if self._rewritten is None else min(self._rewritten, offset)
        k = bisect.bisect_left(self._ends, offset + 1)
        del self._starts[k + 1:], self._ends[k + 1:]
        if k < len(self._starts):
            if self._starts[k] >= offset:
                del self._starts[k], self._ends[k]
            else:
                self._ends[k] = offset

    def holes(self) -> list[tuple[int, int]]:
        """Missing ranges below the known size (or the highest byte seen, with an open end if the size is unknown)."""
        top = self.size if self.size is not None else (self._ends[-1] if self._ends else 0)
        out, pos = [], 0
        for a, b in zip(self._starts, self._ends, strict=True):
            if a > pos:
                out.append((pos, min(a, top)))
            pos = max(pos, b)
        if pos < top:
            out.append((pos, top))
        return [(a, b) for a, b in out if b > a]

    def prefix(self) -> int:
        """How many bytes from the start are all here (what a reader may take as the file so far)."""
        return self._ends[0] if self._starts and self._starts[0] == 0 else 0

    def read(self, start: int, stop: int) -> bytes:
        """Bytes ``[start, stop)`` of the copy as it stands."""
        self._file.flush()
        return os.pread(self._file.fileno(), max(0, stop - start), start)

    def close(self) -> None:
        if not self._file.closed:
            if self.size is not None:
                self._file.truncate(self.size)
            self._file.close()


async def fill_holes(assembler: StreamAssembler, fetch: Callable[..., Any], key: str, *,
                     timeout: float = 5.0, max_queries: int = 10_000, final: bool = True) -> None:
    """Ask the agent's queryable (``fetch(key, parameters, timeout)`` -> payloads) for what ``assembler`` lacks:
    every hole, then — while the size is unknown (no end chunk came) — what lies past the last byte seen.
    ``final``: the run is over, so a reply's size is the file's for good (``False`` while it goes on)."""
    for _ in range(max_queries):
        holes = assembler.holes()
        if assembler.size is None:
            top = assembler._ends[-1] if assembler._ends else 0
            holes.append((top, top + MAX_REPLY_BYTES))
        if not holes:
            return
        start, stop = holes[0]
        replies = await fetch(key, f"from={start};to={min(stop, start + MAX_REPLY_BYTES)}", timeout)
        chunks = []
        for payload in replies:
            try:
                chunks.append(decode_chunk(payload))
            except ChunkError as exc:
                assembler.stats.refused[str(exc)] += 1  # type: ignore[index]
        useful = [c for c in chunks if c.offset == start]
        if not useful:
            break  # the agent is gone (or refuses): the rest stays missing
        chunk = max(useful, key=lambda c: len(c.data))
        before = assembler.stats.bytes
        if not assembler.add(chunk):
            break  # refused (a reply of an earlier life, say): asking again would get the same
        assembler.stats.fetched_bytes += assembler.stats.bytes - before
        if (final and chunk.size is not None and assembler.size is None
                and chunk.offset + len(chunk.data) >= chunk.size):
            assembler.size = chunk.size  # the agent's file ends here (as far as it has written)
        if not chunk.data:
            break  # asked past the end of what the agent has: nothing more to get
    assembler.stats.missing_bytes = sum(b - a for a, b in assembler.holes())
