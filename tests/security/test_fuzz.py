"""Fuzzing the receive path: 120 000 seeded inputs through an agent's shell (decode, envelope, guard, the core's
field check) and 30 000 through the start listener. Anything but a counted ``WireError`` fails: an exception
escaping ``on_data`` or the listener, a message kept that a strict re-check refuses, or a count that does not add up.

Inputs: mutations of valid payloads (bit flips, inserted, deleted and overwritten bytes, truncations, splices),
valid maps with one value replaced by a random msgpack value (nested up to past msgpack's depth limit, huge and
negative ints, NaN and infinities, float32, ext types, invalid UTF-8), random msgpack values, random bytes.
"""

from __future__ import annotations

import asyncio
import math
import random
import struct
import time
from typing import Any

import msgpack
import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.runtime.agent import cores_for
from lftrack.agents.runtime.guard import guard_for
from lftrack.agents.runtime.process import StartListener, StartPolicy
from lftrack.agents.runtime.shell import AgentShell
from lftrack.transport import keys
from lftrack.transport.errors import REJECT_REASONS
from lftrack.transport.wire import Message, StartMessage, decode, decode_start, encode, encode_start

pytestmark = pytest.mark.timeout(300)

SEED = 20261216
RUN = "fuzz"
SCENARIO = scenarios.load("paper-first-order")
ME = "f1"
SENDERS = ("leader", "f2", "f5")


def _random_value(rng: random.Random, depth: int = 0) -> Any:
    kind = rng.randrange(14 if depth < 6 else 10)
    if kind == 0:
        return None
    if kind == 1:
        return rng.random() < 0.5
    if kind == 2:
        return rng.choice([0, 1, -1, 2**63 - 1, -(2**63), 2**64 - 1, rng.randrange(-(2**63), 2**64)])
    if kind == 3:
        return rng.choice([math.nan, math.inf, -math.inf, 1.7e308, -0.0, 5e-324, rng.uniform(-1e6, 1e6)])
    if kind == 4:
        return "".join(rng.choice("abcfxl_0123/*$#leader") for _ in range(rng.randrange(12)))
    if kind == 5:
        return bytes(rng.randrange(256) for _ in range(rng.choice([0, 1, 7, 8, 16, 24, 25, 32])))
    if kind == 6:
        return msgpack.ExtType(rng.randrange(128), bytes(rng.randrange(4)))
    if kind == 7:
        return rng.choice(["v", "r", "s", "d", "n", "t", "f", "x0", "u0", "x0_hat", "u0_hat", ME, RUN])
    if kind == 8:
        return struct.pack("<d", rng.choice([math.nan, math.inf, 1e300, 0.5]))
    if kind == 9:
        return rng.uniform(-1e3, 1e3)
    if kind in (10, 11):
        return [_random_value(rng, depth + 1) for _ in range(rng.randrange(4))]
    if kind == 12:
        return {_random_key(rng): _random_value(rng, depth + 1) for _ in range(rng.randrange(4))}
    return _deep(rng.randrange(1, 1200))


def _random_key(rng: random.Random) -> Any:
    return rng.choice(["v", "r", "s", "d", "n", "t", "f", "x0", "u0", "x0_hat", "u0_hat", "mac", "t0", "speed",
                       "duration", "", "Z" * 30, b"r"])


class _Deep:
    """A marker: packed by hand as ``depth`` nested one-element arrays (msgpack's packer refuses that depth)."""

    def __init__(self, depth: int) -> None:
        self.depth = depth


def _deep(depth: int) -> _Deep:
    return _Deep(depth)


def _pack(value: Any) -> bytes:
    """msgpack of ``value``, with :class:`_Deep` anywhere inside packed by hand."""
    if isinstance(value, _Deep):
        return b"\x91" * value.depth + b"\xa1a"
    if isinstance(value, list):
        return _array_head(len(value)) + b"".join(_pack(v) for v in value)
    if isinstance(value, dict):
        return _map_head(len(value)) + b"".join(_pack(k) + _pack(v) for k, v in value.items())
    return msgpack.packb(value, use_bin_type=True)


def _array_head(n: int) -> bytes:
    return bytes([0x90 | n]) if n < 16 else b"\xdc" + n.to_bytes(2, "big")


def _map_head(n: int) -> bytes:
    return bytes([0x80 | n]) if n < 16 else b"\xde" + n.to_bytes(2, "big")


def _valid(rng: random.Random) -> tuple[str, dict[str, Any]]:
    src = rng.choice(SENDERS)
    names = SCENARIO.algorithm.leader_fields if src == "leader" else SCENARIO.algorithm.shared
    fields = {q: struct.pack("<d", rng.uniform(-10, 10)) for q in names}
    obj = {"v": 1, "r": RUN, "s": src, "d": ME, "n": rng.randrange(2**20), "t": rng.uniform(0, 40), "f": fields}
    return keys.data_key(RUN, src, ME), obj


def _mutate(rng: random.Random, payload: bytes, other: bytes) -> bytes:
    data = bytearray(payload)
    for _ in range(rng.randrange(1, 6)):
        op = rng.randrange(6)
        pos = rng.randrange(len(data) + 1)
        if op == 0 and data and pos < len(data):
            data[pos] ^= 1 << rng.randrange(8)
        elif op == 1:
            data[pos:pos] = bytes([rng.choice([0xC1, 0xC0, 0xDD, 0xDF, 0xCB, 0xD9, 0x91, rng.randrange(256)])])
        elif op == 2 and data and pos < len(data):
            del data[pos:pos + rng.randrange(1, 4)]
        elif op == 3 and data and pos < len(data):
            data[pos] = rng.randrange(256)
        elif op == 4:
            data = data[:pos]
        else:
            cut = rng.randrange(len(other) + 1)
            data = data[:pos] + other[cut:]
    return bytes(data)


def _inputs(rng: random.Random, n: int) -> list[tuple[str, bytes]]:
    out: list[tuple[str, bytes]] = []
    valid = [_valid(rng) for _ in range(64)]
    packed = [(key, msgpack.packb(obj, use_bin_type=True)) for key, obj in valid]
    for i in range(n):
        key, obj = valid[i % len(valid)]
        kind = i % 10
        if kind < 4:  # mutations of valid payloads
            payload = _mutate(rng, packed[i % len(packed)][1], packed[rng.randrange(len(packed))][1])
        elif kind < 7:  # a valid map with one value (or the field map's) replaced
            changed = dict(obj)
            if rng.random() < 0.3:
                changed["f"] = {**obj["f"], _random_key(rng): _random_value(rng)}
            elif rng.random() < 0.2:
                changed[_random_key(rng)] = _random_value(rng)
            else:
                changed[rng.choice(list(obj))] = _random_value(rng)
            payload = _pack(changed)
        elif kind < 9:  # a random msgpack value
            payload = _pack(_random_value(rng))
        else:  # random bytes
            payload = bytes(rng.randrange(256) for _ in range(rng.randrange(64)))
        if rng.random() < 0.05:  # on a key that does not fit
            key = rng.choice([keys.data_key(RUN, "f3", ME), f"lftrack/{RUN}/{'x' * rng.randrange(1, 300)}/{ME}",
                              keys.data_key("other", "leader", ME)])
        out.append((key, payload))
    return out


def test_the_shell_turns_120000_fuzzed_payloads_into_counted_wire_errors_or_valid_messages() -> None:
    rng = random.Random(SEED)
    inputs = _inputs(rng, 120_000)
    assert len(inputs) >= 100_000
    core = cores_for(SCENARIO, RUN)[ME]
    guard = guard_for(SCENARIO)
    shell = AgentShell(core, run=RUN, record=lambda r: None, guard=guard)
    kept_seen: list[bytes] = []
    original = core.on_message

    def on_message(msg: Message, now: float) -> bool:
        kept = original(msg, now)
        if kept and len(kept_seen) < 5000:
            kept_seen.append(encode(msg))
        return kept

    core.on_message = on_message  # type: ignore[method-assign]
    started = time.monotonic()
    for k, (key, payload) in enumerate(inputs):
        shell.on_data(key, payload, now=20.0 + k * 1e-4)  # anything but WireError propagates and fails here
        if k % 5000 == 0:
            assert shell.tick(20.0 + k * 1e-4, lambda key, payload: None)  # and the agent keeps computing
    took = time.monotonic() - started
    stats = shell.statistics()
    assert set(stats.rejected) <= set(REJECT_REASONS)
    assert sum(stats.received.values()) + sum(stats.rejected.values()) + stats.stale == len(inputs)
    assert sum(stats.rejected.values()) > 0.9 * len(inputs)  # most are junk, as meant
    assert {"malformed", "type", "missing", "unknown_field", "dim", "non_finite"} <= set(stats.rejected)
    for payload in kept_seen:  # what was kept passes every check again, strictly
        msg = decode(payload)
        guard.check(msg, now=40.0 + 20.0)
        assert all(np.isfinite(v).all() for v in msg.fields.values())
    assert math.isfinite(float(core.last["u"][0]))
    print(f"\n{len(inputs)} payloads in {took:.1f} s: kept {sum(stats.received.values())}, stale {stats.stale}, "
          f"refused {dict(sorted(stats.rejected.items()))}")


@pytest.mark.asyncio
async def test_the_start_listener_turns_30000_fuzzed_starts_into_counted_refusals() -> None:
    rng = random.Random(SEED + 1)
    token, t0 = b"fuzz token", 1_800_000_000.0
    good = StartMessage(t0, 40.0, 2.0)
    signed = encode_start(good, token=token, run=RUN)
    base = msgpack.unpackb(signed)
    started: asyncio.Future[StartMessage] = asyncio.get_running_loop().create_future()
    listener = StartListener("f1", started, policy=StartPolicy(RUN, token, 2.0, 40.0), wall=lambda: t0 - 1.0,
                             interval=3600.0)
    key = keys.control_key(RUN)
    n, valid = 30_000, 0
    for i in range(n):
        kind = i % 4
        if kind == 0:
            payload = _mutate(rng, signed, encode_start(StartMessage(t0 + rng.uniform(-5, 5), 40.0, 2.0)))
        elif kind == 1:
            changed = dict(base)
            changed[rng.choice([*base, _random_key(rng)])] = _random_value(rng)
            payload = _pack(changed)
        elif kind == 2:
            payload = _pack(_random_value(rng))
        else:
            payload = bytes(rng.randrange(256) for _ in range(rng.randrange(300)))
        before = listener.rejected.total()
        listener(key, payload)  # never raises
        if listener.rejected.total() == before:  # taken (or a repeat of it): then it is the coordinator's start
            assert decode_start(payload, token=token, run=RUN) == good
            valid += 1
    listener(key, signed)
    assert started.result() == good
    assert set(listener.rejected) <= set(REJECT_REASONS) and "unauthorised" in listener.rejected
    assert listener.rejected.total() + valid == n and valid < 10
