"""The control plane: the start message codec (one crafted payload per reject reason, fuzzing), its keys, and the
agent's listener (a bad start is counted and logged, never raised)."""

from __future__ import annotations

import asyncio
import logging
import math
from typing import Any

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lftrack.agents.runtime.process import StartListener
from lftrack.transport import keys
from lftrack.transport.errors import InvalidKeyError
from lftrack.transport.wire import (
    MAX_CLOCK_SKEW,
    MAX_DURATION,
    MAX_SPEED,
    REJECT_REASONS,
    START_MAX_SIZE,
    StartMessage,
    WireError,
    decode_start,
    encode_start,
)

T0 = 1_700_000_000.0  # a wall time (epoch s)


def packed(**overrides: Any) -> bytes:
    """A start payload with keys replaced (or removed when the value is ...)."""
    obj: dict[str, Any] = {"t0": T0, "duration": 60.0, "speed": 2.0}
    for key, value in overrides.items():
        if value is ...:
            obj.pop(key, None)
        else:
            obj[key] = value
    return msgpack.packb(obj)


def reason_of(payload: bytes, **kwargs: Any) -> str:
    with pytest.raises(WireError) as info:
        decode_start(payload, **kwargs)
    assert info.value.reason in REJECT_REASONS
    return info.value.reason


@settings(max_examples=300, deadline=None)
@given(st.floats(-1e12, 1e12), st.floats(1e-9, MAX_DURATION), st.floats(1e-9, MAX_SPEED))
def test_round_trip_is_exact(t0: float, duration: float, speed: float) -> None:
    start = StartMessage(t0, duration, speed)
    payload = encode_start(start)
    assert len(payload) <= START_MAX_SIZE
    assert decode_start(payload) == start
    assert decode_start(payload, now=t0) == start


def test_ints_are_numbers_and_the_end_is_t0_plus_duration_over_speed() -> None:
    start = decode_start(msgpack.packb({"t0": 1_700_000_000, "duration": 60, "speed": 2}))
    assert start == StartMessage(T0, 60.0, 2.0) and type(start.t0) is float
    assert start.end == T0 + 30.0


@pytest.mark.parametrize(("payload", "reason"), [
    (packed(t0=math.nan), "non_finite"),
    (packed(duration=math.inf), "non_finite"),
    (packed(speed=-math.inf), "non_finite"),
    (packed(speed=-1.0), "out_of_range"),
    (packed(speed=0.0), "out_of_range"),
    (packed(speed=MAX_SPEED * 2), "out_of_range"),
    (packed(duration=0.0), "out_of_range"),
    (packed(duration=-5.0), "out_of_range"),
    (packed(duration=MAX_DURATION * 2), "out_of_range"),
    (packed(t0="soon"), "type"),
    (packed(duration=True), "type"),
    (packed(speed=None), "type"),
    (packed(speed=[2.0]), "type"),
    (packed(t0=b"\x00" * 8), "type"),
    (packed(seed=3), "unknown_field"),
    (packed(speed=...), "missing"),
    (packed(t0=..., extra=1.0), "missing"),
    (msgpack.packb([T0, 60.0, 2.0]), "malformed"),
    (packed() + b"\x00", "malformed"),
    (b"\xc1", "malformed"),
    (b"", "malformed"),
    (packed(pad="x" * 300), "oversize"),
    (b"\xc1" * (START_MAX_SIZE + 1), "oversize"),  # before unpacking: not "malformed"
])
def test_decode_rejects_with_the_right_reason(payload: bytes, reason: str) -> None:
    assert reason_of(payload) == reason


def test_the_run_must_be_within_a_day_of_the_receivers_clock() -> None:
    payload = packed()  # from T0 for 30 wall s
    assert decode_start(payload, now=T0 - MAX_CLOCK_SKEW) == decode_start(payload)
    assert decode_start(payload, now=T0 + 30.0 + MAX_CLOCK_SKEW).t0 == T0  # restarted late, it still rejoins
    assert reason_of(payload, now=T0 - MAX_CLOCK_SKEW - 1.0) == "clock_skew"
    assert reason_of(payload, now=T0 + 30.0 + MAX_CLOCK_SKEW + 1.0) == "clock_skew"
    assert reason_of(packed(t0=1e300), now=T0) == "clock_skew"


@pytest.mark.parametrize("args", [(math.nan, 60.0, 1.0), (T0, 60.0, 0.0), (T0, -1.0, 1.0), (T0, 60.0, 1e4),
                                  (T0, 10**400, 1.0), ("now", 60.0, 1.0), (T0, 60.0, True)])
def test_the_sender_cannot_build_an_invalid_start(args: tuple[Any, ...]) -> None:
    with pytest.raises(ValueError, match="invalid start message"):
        StartMessage(*args)


msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=8)
    | st.binary(max_size=32),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner, max_size=4),
    max_leaves=12,
)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300), msgpack_values,
       st.dictionaries(st.sampled_from(["t0", "duration", "speed", "x"]), msgpack_values | st.just(...)))
def test_junk_gives_wire_error_or_a_valid_start(junk: bytes, value: Any, overrides: dict[str, Any]) -> None:
    for payload in (junk, msgpack.packb(value), packed(**overrides)):
        try:
            start = decode_start(payload, now=T0)
        except WireError as exc:
            assert exc.reason in REJECT_REASONS
        else:
            assert decode_start(encode_start(start)) == StartMessage(start.t0, start.duration, start.speed)


def test_control_keys_are_scoped_by_run_and_never_data_keys() -> None:
    assert keys.control_key("r1") == "lftrack/r1/control/start"
    assert keys.coordinator_key("r1") == "lftrack/r1/control/coordinator"
    for key in (keys.control_key("r1"), keys.coordinator_key("r1")):
        with pytest.raises(InvalidKeyError):
            keys.parse_data_key(key)  # so a FaultyTransport passes them through untouched
        assert not keys.key_matches(keys.alive_pattern("r1"), key)
        assert not keys.key_matches(keys.inbox_key("r1", "f1"), key)
    with pytest.raises(InvalidKeyError):
        keys.control_key("no/slashes")


@pytest.mark.asyncio
async def test_the_agent_counts_and_logs_bad_starts_and_takes_the_first_good_one(
        caplog: pytest.LogCaptureFixture) -> None:
    started: asyncio.Future[StartMessage] = asyncio.get_running_loop().create_future()
    monotonic = iter([0.0, 1.0, 2.0, 10.0, 11.0]).__next__
    listener = StartListener("f2", started, interval=5.0, wall=lambda: T0, monotonic=monotonic)
    key = keys.control_key("r1")
    with caplog.at_level(logging.WARNING, logger="lftrack.agent"):
        for payload in (b"\xc1", packed(speed=-1.0), packed(speed=math.nan), packed(t0=T0 + 2 * MAX_CLOCK_SKEW)):
            listener(key, payload)  # never raises
        assert not started.done()
        listener(key, packed())
        listener(key, packed(duration=1.0))  # a later valid start changes nothing
        listener(key, b"junk")
    assert started.result() == StartMessage(T0, 60.0, 2.0)
    assert listener.rejected == {"malformed": 2, "out_of_range": 1, "non_finite": 1, "clock_skew": 1}
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2, lines  # at 0 s, at 10 s (3 since); at 11 s it is within the interval
    assert "ignored 1 invalid start message(s)" in lines[0] and "malformed" in lines[0]
    assert "ignored 3 invalid start message(s)" in lines[1] and "clock_skew" in lines[1]
