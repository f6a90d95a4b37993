"""The coordinator's start message (public as :mod:`lftrack.transport.wire`'s): strict, bounded, and small.

A start is the msgpack map ``{"t0": <epoch s>, "duration": <simulated s>, "speed": <simulated s per wall s>}``
on :func:`~lftrack.transport.keys.control_key`. The coordinator repeats it (it is idempotent); an agent
takes the first valid one and counts the rest of what it cannot read, by :class:`WireError` reason.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any

import msgpack

from lftrack.transport.errors import WireError

__all__ = ["MAX_CLOCK_SKEW", "MAX_DURATION", "MAX_SPEED", "START_MAX_SIZE", "StartMessage", "decode_start",
           "encode_start"]

START_MAX_SIZE = 256  # bytes (a valid start packs into about 45)
MAX_SPEED = 1e3  # simulated seconds per wall second
MAX_DURATION = 1e7  # simulated seconds (about 116 days)
MAX_CLOCK_SKEW = 86400.0  # wall seconds between the receiver's clock and the run's [t0, end]
_START_KEYS = ("t0", "duration", "speed")


def _start_problem(t0: Any, duration: Any, speed: Any) -> tuple[str, str] | None:
    """``(reason, detail)`` if these are not the values of a start message, else ``None``."""
    for name, value in zip(_START_KEYS, (t0, duration, speed), strict=True):
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            return "type", f"{name} must be a number, got {type(value).__name__}"
        try:
            finite = math.isfinite(value)
        except OverflowError:  # an int beyond float64
            finite = False
        if not finite:
            return "non_finite", f"{name} is {value!r}"
    if not 0 < speed <= MAX_SPEED:
        return "out_of_range", f"speed must be in (0, {MAX_SPEED:g}] simulated s per wall s, got {speed!r}"
    if not 0 < duration <= MAX_DURATION:
        return "out_of_range", f"duration must be in (0, {MAX_DURATION:g}] simulated s, got {duration!r}"
    return None


@dataclass(frozen=True, slots=True)
class StartMessage:
    """The coordinator's start of a run: every agent starts its simulated clock at wall time ``t0``.

    ``t0`` is in epoch seconds, ``duration`` in simulated seconds (``0 < duration <= MAX_DURATION``), ``speed``
    in simulated seconds per wall second (``0 < speed <= MAX_SPEED``); all finite. Construction checks them
    and raises ``ValueError`` (a bug in the sender, not a bad packet); :func:`decode_start` raises
    :class:`WireError` instead.
    """

    t0: float
    duration: float
    speed: float

    def __post_init__(self) -> None:
        problem = _start_problem(self.t0, self.duration, self.speed)
        if problem is not None:
            raise ValueError(f"invalid start message: {problem[1]}")
        for name in _START_KEYS:
            object.__setattr__(self, name, float(getattr(self, name)))

    @property
    def end(self) -> float:
        """Wall time (epoch s) at which the run ends: ``t0 + duration / speed``."""
        return self.t0 + self.duration / self.speed


def encode_start(start: StartMessage) -> bytes:
    """Serialize ``start``: the msgpack map ``{"t0", "duration", "speed"}`` of float64 values."""
    return msgpack.packb({"t0": start.t0, "duration": start.duration, "speed": start.speed})


def decode_start(payload: bytes, *, now: float | None = None, max_size: int = START_MAX_SIZE) -> StartMessage:
    """Parse and validate a start message; raise :class:`WireError` if it is not one.

    The size is checked before unpacking; then the map must have exactly the keys ``t0``, ``duration`` and
    ``speed``, with finite numbers (int or float) in bounds. With the receiver's wall clock ``now`` (epoch
    s), the run must also overlap ``[now - MAX_CLOCK_SKEW, now + MAX_CLOCK_SKEW]``: ``t0`` at most a day
    ahead, the end at most a day behind (an agent that restarts late in a long run still rejoins it).
    """
    if len(payload) > max_size:
        raise WireError("oversize", f"start message of {len(payload)} bytes > max_size {max_size}")
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # unpackb raises a zoo of types on junk
        raise WireError("malformed", f"start message is not one msgpack object: {type(exc).__name__}: {exc}") from None
    if type(obj) is not dict:
        raise WireError("malformed", f"start message is a {type(obj).__name__}, expected a map")
    missing = [k for k in _START_KEYS if k not in obj]
    if missing:
        raise WireError("missing", f"start message lacks {missing}")
    if len(obj) != len(_START_KEYS):
        unknown = sorted(map(repr, obj.keys() - set(_START_KEYS)))
        raise WireError("unknown_field", f"start message has unexpected keys {unknown}")
    problem = _start_problem(obj["t0"], obj["duration"], obj["speed"])
    if problem is not None:
        raise WireError(*problem)
    start = StartMessage(obj["t0"], obj["duration"], obj["speed"])
    if now is not None and not start.t0 - MAX_CLOCK_SKEW <= now <= start.end + MAX_CLOCK_SKEW:
        raise WireError("clock_skew", f"the run starts at t0 = {start.t0:.3f} and ends at {start.end:.3f}, more than "
                        f"{MAX_CLOCK_SKEW:g} s from this machine's clock ({now:.3f}): is a clock wrong?")
    return start
