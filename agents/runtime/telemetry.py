"""Per-agent telemetry: append-only msgpack records, flushed at least every second; merged after a run.

A record is a map with ``"k"`` (kind) and ``"t"`` (the agent's simulated time):

- ``{"k": "tick", "t": .., "late": wall s, "v": {name: [floats]}, "age": {sender: s}}`` every tick;
- ``{"k": "event", "t": .., "what": str, ...}`` for anything worth a line in the run record;
- ``{"k": "stats", "t": .., ...}`` counters at the end (and on a clean stop);
- the inputs of the agent's core, when it records them (real runs do; :mod:`~lftrack.agents.runtime.replay`):
  ``{"k": "rx", "t": arrival, "p": payload bytes}`` for every message handed to the core, and
  ``{"k": "restart", "t": .., "resume": bool, "down_for": s}``.

A crash loses at most the unflushed tail; :func:`read_records` ignores a truncated last record.
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, BinaryIO

import msgpack
import numpy as np

__all__ = ["TelemetryWriter", "merge", "read_records", "rx_record", "tick_record"]


def tick_record(t: float, values: Mapping[str, np.ndarray], *, late: float = 0.0,
                ages: Mapping[str, float] | None = None) -> dict[str, Any]:
    return {"k": "tick", "t": t, "late": late, "v": {k: np.asarray(v, dtype=float).tolist() for k, v in values.items()},
            "age": dict(ages or {})}


def rx_record(t: float, payload: bytes) -> dict[str, Any]:
    return {"k": "rx", "t": t, "p": bytes(payload)}


_last_life = 0


def new_life() -> int:
    """A writer's life id: wall milliseconds, then 20 random bits (below 2**63 until the year 2248), and larger
    than the last one made in this process. A restarted writer (seconds later, on the same host) has a larger id
    than the one that crashed: copies follow the larger."""
    global _last_life
    _last_life = max((time.time_ns() // 1_000_000) << 20 | secrets.randbits(20), _last_life + 1)
    return _last_life


class TelemetryWriter:
    """Append records to ``path``; flushes when ``flush_every`` wall seconds have passed, and on close.

    ``on_flush(offset, data, fresh, (life, begins))`` (optional) receives every flushed byte range of the file —
    ``fresh`` on the first one of this writer, sent as it opens: nothing at or after ``offset`` is valid but what
    follows (a restarted agent's writer starts where its crashed run's last complete record ended) — as telemetry
    over Zenoh sends it. :attr:`life` names this writer (:func:`new_life`: a later writer has a larger one),
    :attr:`begins` is the offset its records start at.
    """

    def __init__(self, path: Path, *, flush_every: float = 0.5, wall: Callable[[], float] = time.monotonic,
                 on_flush: Callable[[int, bytes, bool, tuple[int, int]], None] | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        _drop_partial_tail(self.path)  # a restarted agent appends after its crashed run's last full record
        self._file: BinaryIO | None = open(self.path, "ab")  # noqa: SIM115 (owned until close)
        self._pack = msgpack.Packer(use_bin_type=True).pack
        self._wall, self._every = wall, flush_every
        self._last_flush = wall()
        self.records = 0
        self._on_flush = on_flush
        self.offset = self.begins = self._file.tell()  # offset: the first byte not yet handed to on_flush
        self.life = new_life()
        self._pending = bytearray()
        self._fresh = True
        self.flush()  # the fresh mark goes out at once: a copy cuts the crashed life's torn tail now

    def write(self, record: Mapping[str, Any]) -> None:
        if self._file is None:
            raise ValueError(f"telemetry {self.path} is closed")
        data = self._pack(record)
        self._file.write(data)
        if self._on_flush is not None:
            self._pending += data
        self.records += 1
        now = self._wall()
        if now - self._last_flush >= self._every:
            self.flush()
            self._last_flush = now

    def flush(self) -> None:
        if self._file is not None:
            self._file.flush()
            if self._on_flush is not None and (self._pending or self._fresh):
                data = bytes(self._pending)
                self._pending.clear()
                self._on_flush(self.offset, data, self._fresh, self.life_mark)
                self.offset += len(data)
                self._fresh = False

    @property
    def life_mark(self) -> tuple[int, int]:
        """``(life, begins)``: what every chunk and file reply of this writer carries."""
        return self.life, self.begins

    def close(self) -> None:
        if self._file is not None:
            self.flush()
            self._file.close()
            self._file = None

    def __enter__(self) -> TelemetryWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _complete_length(data: bytes) -> int:
    """Bytes of ``data`` that hold complete records."""
    unpacker = msgpack.Unpacker(raw=False, strict_map_key=False)
    unpacker.feed(data)
    end = 0
    try:
        for _ in unpacker:
            end = unpacker.tell()
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError):
        pass
    return end


def _drop_partial_tail(path: Path) -> None:
    if path.exists() and path.stat().st_size:
        data = path.read_bytes()
        end = _complete_length(data)
        if end < len(data):
            with open(path, "r+b") as f:
                f.truncate(end)


def read_records(path: Path) -> list[dict[str, Any]]:
    """All complete records of a telemetry file (a truncated tail from a crash is dropped)."""
    out: list[dict[str, Any]] = []
    unpacker = msgpack.Unpacker(raw=False, strict_map_key=False)
    unpacker.feed(Path(path).read_bytes())
    try:
        for rec in unpacker:
            if isinstance(rec, dict):
                out.append(rec)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError):
        pass
    return out


def _series(records: Iterable[Mapping[str, Any]]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    ticks = [r for r in records if r.get("k") == "tick"]
    t = np.array([r["t"] for r in ticks], dtype=float)
    names = sorted({n for r in ticks for n in r["v"]})
    values = {n: np.array([r["v"].get(n, [np.nan]) for r in ticks], dtype=float) for n in names}
    return t, values


def _resample(t: np.ndarray, y: np.ndarray, grid: np.ndarray, hold: float) -> np.ndarray:
    """Linear interpolation per component; the end values are held for ``hold`` s, NaN beyond."""
    return resampler(t, grid, hold)(y)


def resampler(t: np.ndarray, grid: np.ndarray, hold: float) -> Callable[[np.ndarray], np.ndarray]:
    """``y -> _resample(t, y, grid, hold)``, with what depends only on ``t`` and ``grid`` done once (the batched
    engine resamples every signal of every follower of a run on the same ticks)."""
    if t.size == 0:
        return lambda y: np.full((grid.size, y.shape[1]), np.nan)
    order = np.argsort(t, kind="stable")
    t = t[order]
    inside = (grid >= t[0] - hold) & (grid <= t[-1] + hold)
    if hold > 0 and t.size > 1:  # no interpolation across an outage (crash, partition of telemetry)
        idx = np.clip(np.searchsorted(t, grid), 1, t.size - 1)
        inside &= (t[idx] - t[idx - 1]) <= 5 * hold
    at = grid[inside]

    def apply(y: np.ndarray) -> np.ndarray:
        out = np.full((grid.size, y.shape[1]), np.nan)
        y = y[order]
        for k in range(y.shape[1]):
            out[inside, k] = np.interp(at, t, y[:, k])
        return out

    return apply


def merge(records: Mapping[str, list[dict[str, Any]]], followers: list[str], grid: np.ndarray, *,
          hold: float = 0.0) -> dict[str, np.ndarray]:
    """Per-agent tick records → one time series on ``grid`` (the contract of ``lftrack.agents.analysis``).

    Values are interpolated linearly between an agent's ticks; its first and last values are held for
    ``hold`` simulated seconds (about a tick) so the grid's ends are covered. Gaps stay NaN.
    """
    ts: dict[str, np.ndarray] = {"t": grid}
    t, values = _series(records.get("leader", []))
    for name in ("x0", "v0", "u0"):
        if name in values:
            ts[name] = _resample(t, values[name], grid, hold)
    series = {fid: _series(records.get(fid, [])) for fid in followers}
    names = sorted({n for _, values in series.values() for n in values})
    dim = ts["x0"].shape[1] if "x0" in ts else next((v.shape[1] for _, vs in series.values() for v in vs.values()), 1)
    for name in names:  # a follower without a value (no ticks yet, crashed at once) is NaN, never dropped
        ts[name] = np.stack([_resample(t, values[name], grid, hold) if name in values
                             else np.full((grid.size, dim), np.nan) for t, values in series.values()], axis=1)
    return ts
