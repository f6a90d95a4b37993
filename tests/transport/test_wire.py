"""The wire codec: round trips, one crafted payload per reject reason, envelope checks, fuzzing."""

from __future__ import annotations

import math
import struct
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lftrack.transport import errors
from lftrack.transport.wire import REJECT_REASONS, Message, WireError, check_envelope, decode, encode

# field names as algorithms declare them (the wire only checks their form)
NAMES = ["x0", "v0", "u0", "x0_hat", "v0_hat", "u0_hat", "x", "v", "x0_relay", "t_relay"]


def make(**overrides: Any) -> Message:
    args: dict[str, Any] = {
        "run": "r1",
        "src": "leader",
        "dst": "f1",
        "seq": 7,
        "stamp": 1.25,
        "fields": {"x0": [1.0], "u0": [0.5], "x": [-2.0]},
    }
    return Message(**(args | overrides))


def raw(**overrides: Any) -> dict[str, Any]:
    """The payload map of ``make()``, with keys replaced (or removed when the value is ...)."""
    obj = msgpack.unpackb(encode(make()))
    for key, value in overrides.items():
        if value is ...:
            del obj[key]
        else:
            obj[key] = value
    return obj


def reason_of(payload: bytes, **kwargs: Any) -> str:
    with pytest.raises(WireError) as info:
        decode(payload, **kwargs)
    assert info.value.reason in REJECT_REASONS
    return info.value.reason


def test_round_trip_is_exact_and_compact() -> None:
    msg = make(fields={"x0": [1.0, -0.0, 5e-324], "u0_hat": np.array([1, 2, 3])})
    payload = encode(msg)
    out = decode(payload)
    assert out == msg and out.dim == 3
    assert [a.tobytes() for a in out.fields.values()] == [a.tobytes() for a in msg.fields.values()]
    assert all(a.dtype == np.float64 and not a.flags.writeable for a in out.fields.values())
    assert len(encode(make())) < 100


def test_message_copies_and_freezes_its_fields() -> None:
    source = np.array([1.0, 2.0])
    msg = make(fields={"x": source})
    source[0] = 99.0
    assert msg.fields["x"][0] == 1.0
    with pytest.raises(ValueError, match="read-only"):
        msg.fields["x"][0] = 5.0
    with pytest.raises(TypeError):
        msg.fields["v0"] = np.zeros(2)  # type: ignore[index]
    assert hash(msg) == hash(make(fields={"x": [1.0, 2.0]}))


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"run": "a/b"}, "run id"),
        ({"src": "alive"}, "reserved"),
        ({"dst": "f0"}, "agent id"),
        ({"seq": -1}, "seq"),
        ({"seq": True}, "seq"),
        ({"seq": 2**64}, "seq"),
        ({"stamp": math.inf}, "finite"),
        ({"fields": {}}, "at least one"),
        ({"fields": {"Y-1": [1.0]}}, "unknown"),
        ({"fields": {"x": [1.0], "x0": [1.0, 2.0]}}, "same dim"),
        ({"fields": {"x": [[1.0]]}}, "vector"),
        ({"fields": {"x": [1.0] * 4}}, "vector"),
        ({"fields": {"x": [math.nan]}}, "non-finite"),
    ],
)
def test_message_rejects_bad_arguments(overrides: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make(**overrides)


NAN = struct.pack("<d", math.nan)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xc1", "malformed"),  # never-used msgpack byte
        (b"", "malformed"),
        (msgpack.packb([1, 2]), "malformed"),
        (encode(make()) + b"\x00", "malformed"),  # trailing bytes
        (msgpack.packb(raw(v=2)), "version"),
        (msgpack.packb(raw(v="1")), "type"),
        (msgpack.packb(raw(v=...)), "missing"),
        (msgpack.packb(raw(t=...)), "missing"),
        (msgpack.packb(raw(f={})), "missing"),
        (msgpack.packb(raw(n="7")), "type"),
        (msgpack.packb(raw(n=-1)), "type"),
        (msgpack.packb(raw(n=True)), "type"),
        (msgpack.packb(raw(r=5)), "type"),
        (msgpack.packb(raw(s="alive")), "type"),
        (msgpack.packb(raw(t=1)), "type"),
        (msgpack.packb(raw(f=[b"\x00" * 8])), "type"),
        (msgpack.packb(raw(f={"x": [1.0]})), "type"),
        (msgpack.packb(raw(t=math.nan)), "non_finite"),
        (msgpack.packb(raw(f={"x": NAN})), "non_finite"),
        (msgpack.packb(raw(f={"x": struct.pack("<2d", 1.0, math.inf)})), "non_finite"),
        (msgpack.packb(raw(f={"x": b"\x00" * 7})), "dim"),
        (msgpack.packb(raw(f={"x": b"\x00" * 32})), "dim"),
        (msgpack.packb(raw(f={"x": b"\x00" * 8, "x0": b"\x00" * 16})), "dim"),
        (msgpack.packb(raw(f={"x": b"\x00" * 16, "x0": b"\x00" * 8, "u0": b""})), "dim"),
        (msgpack.packb(raw(f={"Y-1": b"\x00" * 8})), "unknown_field"),
        (msgpack.packb(raw(z=1)), "unknown_field"),
    ],
)
def test_decode_rejects_with_the_right_reason(payload: bytes, reason: str) -> None:
    assert reason_of(payload) == reason


def test_decode_rejects_oversize_before_parsing() -> None:
    payload = encode(make())
    assert reason_of(payload, max_size=len(payload) - 1) == "oversize"
    assert decode(payload, max_size=len(payload)) == make()


def test_reasons_are_a_closed_set() -> None:
    assert set(REJECT_REASONS) == set(errors.DECODE_REASONS) | set(errors.ENVELOPE_REASONS)
    with pytest.raises(ValueError, match="unknown WireError reason"):
        WireError("bogus", "x")
    err = WireError("dim", "detail")
    assert isinstance(err, ValueError) and isinstance(err, errors.TransportError)
    assert (err.reason, err.detail, str(err)) == ("dim", "detail", "dim: detail")


def test_check_envelope() -> None:
    msg = make()
    ok = {"key": "lftrack/r1/leader/f1", "run": "r1", "me": "f1", "neighbours": {"leader", "f2"}}
    check_envelope(msg, **ok)
    bad = [
        ({"key": "lftrack/r1/f2/f1"}, "key_mismatch"),
        ({"key": "lftrack/r1/alive/f1"}, "key_mismatch"),
        ({"run": "r2"}, "run_mismatch"),
        ({"me": "f2"}, "wrong_dst"),
        ({"neighbours": {"f2"}}, "not_neighbour"),
    ]
    for override, reason in bad:
        with pytest.raises(WireError) as info:
            check_envelope(msg, **(ok | override))
        assert info.value.reason == reason


ids = st.sampled_from(["leader", "f1", "f2", "f17"])
finite = st.floats(allow_nan=False, allow_infinity=False)


@st.composite
def messages(draw: st.DrawFn) -> Message:
    dim = draw(st.integers(1, 3))
    names = draw(st.lists(st.sampled_from(NAMES), min_size=1, max_size=7, unique=True))
    fields = {name: draw(st.lists(finite, min_size=dim, max_size=dim)) for name in names}
    run = draw(st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True))
    return Message(run, draw(ids), draw(ids), draw(st.integers(0, 2**64 - 1)), draw(finite), fields)


@settings(max_examples=300, deadline=None)
@given(messages())
def test_round_trip_arbitrary_messages(msg: Message) -> None:
    out = decode(encode(msg))
    assert out == msg
    assert struct.pack("<d", out.stamp) == struct.pack("<d", msg.stamp)


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=300))
def test_decode_of_arbitrary_bytes_raises_only_wire_errors(payload: bytes) -> None:
    try:
        decode(payload)
    except WireError as exc:
        assert exc.reason in REJECT_REASONS


def _valid_or_wire_error(payload: bytes) -> None:
    try:
        out = decode(payload)
    except WireError as exc:
        assert exc.reason in REJECT_REASONS
        return
    rebuilt = Message(out.run, out.src, out.dst, out.seq, out.stamp, dict(out.fields))  # revalidates
    assert rebuilt == out and decode(encode(out)) == out


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(messages(), st.data())
def test_mutated_payloads_give_wire_error_or_valid_message(msg: Message, data: st.DataObject) -> None:
    payload = bytearray(encode(msg))
    for _ in range(data.draw(st.integers(1, 4))):
        action = data.draw(st.sampled_from(["flip", "insert", "delete"]))
        pos = data.draw(st.integers(0, len(payload)))
        if action == "insert":
            payload.insert(pos, data.draw(st.integers(0, 255)))
        elif payload and pos < len(payload):
            if action == "flip":
                payload[pos] ^= 1 << data.draw(st.integers(0, 7))
            else:
                del payload[pos]
    _valid_or_wire_error(bytes(payload))


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=32),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner, max_size=4),
    max_leaves=12,
)


@settings(max_examples=300, deadline=None)
@given(msgpack_values, st.dictionaries(st.sampled_from(["v", "r", "s", "d", "n", "t", "f"]), msgpack_values))
def test_structured_junk_gives_wire_error_or_valid_message(junk: Any, overrides: dict[str, Any]) -> None:
    _valid_or_wire_error(msgpack.packb(junk))
    _valid_or_wire_error(msgpack.packb(raw(**overrides)))
