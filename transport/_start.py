"""The coordinator's start message (public as :mod:`lftrack.transport.wire`'s): strict, bounded, and small.

A start is the msgpack map ``{"t0": <epoch s>, "duration": <simulated s>, "speed": <simulated s per wall s>}``
on :func:`~lftrack.transport.keys.control_key`, optionally with ``"mac"``: 32 bytes of HMAC-SHA256 under the
run's **start token** (a secret shared by the coordinator and its agents, never sent) over the run id and the
three values (:func:`start_mac`). A receiver that holds the token accepts only starts with the right ``mac``
(else ``unauthorised``); one without a token ignores it. The coordinator repeats its start (it is idempotent); an
agent takes the first valid one and counts the rest of what it cannot read, by :class:`WireError` reason.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import numbers
import struct
from dataclasses import dataclass
from typing import Any

import msgpack

from lftrack.transport.errors import WireError, shown

__all__ = ["MAC_SIZE", "MAX_CLOCK_SKEW", "MAX_DURATION", "MAX_SPEED", "START_MAX_SIZE", "StartMessage",
           "decode_start", "encode_start", "start_mac"]

START_MAX_SIZE = 256  # bytes (a valid start packs into about 45)
MAX_SPEED = 1e3  # simulated seconds per wall second
MAX_DURATION = 1e7  # simulated seconds (about 116 days)
MAX_CLOCK_SKEW = 86400.0  # wall seconds between the receiver's clock and the run's [t0, end]
MAC_SIZE = 32  # bytes of HMAC-SHA256
_START_KEYS = ("t0", "duration", "speed")
_MAC_DOMAIN = b"lftrack start v1\0"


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
            return "non_finite", f"{name} is {shown(value)}"
    if not 0 < speed <= MAX_SPEED:
        return "out_of_range", f"speed must be in (0, {MAX_SPEED:g}] simulated s per wall s, got {shown(speed)}"
    if not 0 < duration <= MAX_DURATION:
        return "out_of_range", f"duration must be in (0, {MAX_DURATION:g}] simulated s, got {shown(duration)}"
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


def start_mac(token: bytes, run: str, start: StartMessage) -> bytes:
    """HMAC-SHA256 under ``token`` of the run id and the start's three float64 values (what ``"mac"`` holds)."""
    if not isinstance(token, bytes) or not token:
        raise ValueError("a start token must be non-empty bytes")
    message = _MAC_DOMAIN + run.encode() + b"\0" + struct.pack("<3d", start.t0, start.duration, start.speed)
    return hmac.new(token, message, hashlib.sha256).digest()


def encode_start(start: StartMessage, *, token: bytes | None = None, run: str | None = None) -> bytes:
    """Serialize ``start``: the msgpack map ``{"t0", "duration", "speed"}`` of float64 values, plus ``"mac"``
    (:func:`start_mac`) when signed with the run's ``token`` (then ``run`` is required)."""
    obj: dict[str, float | bytes] = {"t0": start.t0, "duration": start.duration, "speed": start.speed}
    if token is not None:
        if run is None:
            raise ValueError("a signed start names its run: encode_start(start, token=..., run=...)")
        obj["mac"] = start_mac(token, run, start)
    return msgpack.packb(obj, use_bin_type=True)


def decode_start(payload: bytes, *, now: float | None = None, max_size: int = START_MAX_SIZE,
                 token: bytes | None = None, run: str | None = None) -> StartMessage:
    """Parse and validate a start message; raise :class:`WireError` if it is not one.

    The size is checked before unpacking; then the map must have exactly the keys ``t0``, ``duration`` and
    ``speed`` (and optionally ``mac``, 32 bytes), with finite numbers (int or float) in bounds. With the
    receiver's wall clock ``now`` (epoch s), the run must also overlap ``[now - MAX_CLOCK_SKEW, now +
    MAX_CLOCK_SKEW]``: ``t0`` at most a day ahead, the end at most a day behind (an agent that restarts late in
    a long run still rejoins it). With the run's start ``token`` (and its ``run`` id), the ``mac`` must be
    there and right, else ``unauthorised``.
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
    mac = obj.get("mac")
    if len(obj) != len(_START_KEYS) + ("mac" in obj):
        unknown = sorted(map(shown, obj.keys() - {*_START_KEYS, "mac"}))
        raise WireError("unknown_field", f"start message has unexpected keys {', '.join(unknown[:8])}")
    if "mac" in obj and (type(mac) is not bytes or len(mac) != MAC_SIZE):
        raise WireError("type", f"a start message's mac must be {MAC_SIZE} bytes, got {shown(mac)}")
    problem = _start_problem(obj["t0"], obj["duration"], obj["speed"])
    if problem is not None:
        raise WireError(*problem)
    start = StartMessage(obj["t0"], obj["duration"], obj["speed"])
    if token is not None:
        if run is None:
            raise ValueError("checking a start's mac needs the run id: decode_start(..., token=..., run=...)")
        if mac is None:
            raise WireError("unauthorised", "start message without a mac, and this agent holds the run's start token")
        if not hmac.compare_digest(mac, start_mac(token, run, start)):
            raise WireError("unauthorised", f"start message with a wrong mac for run {run!r} (not signed with this "
                            "run's start token: another run's, a replay, or forged)")
    if now is not None and not start.t0 - MAX_CLOCK_SKEW <= now <= start.end + MAX_CLOCK_SKEW:
        raise WireError("clock_skew", f"the run starts at t0 = {start.t0:.3f} and ends at {start.end:.3f}, more than "
                        f"{MAX_CLOCK_SKEW:g} s from this machine's clock ({now:.3f}): is a clock wrong?")
    return start
