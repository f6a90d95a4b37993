"""The Transport contract, run against every implementation (memory and Zenoh on loopback).

Zenoh declarations propagate asynchronously, so a test first publishes until one message
gets through ("route up") and only then checks what must or must not arrive; ordering
within one sender's stream is what makes "nothing else arrived" checkable without sleeps.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import pytest
from transport_testkit import Network, Recorder

from lftrack.transport.base import Transport, TransportStatistics
from lftrack.transport.errors import ClosedTransportError, InvalidKeyError
from lftrack.transport.keys import alive_key, alive_pattern, data_key, inbox_key

pytestmark = [pytest.mark.asyncio, pytest.mark.timeout(30)]

RUN = "contract"


async def route_up(sender: Transport, key: str, rec: Recorder) -> None:
    """Publish a probe on ``key`` until ``rec`` has seen something on it."""
    await rec.wait(lambda calls: any(c[0] == key for c in calls), poke=lambda: sender.publish(key, b"probe"))


async def test_implements_protocol(network: Network) -> None:
    transport = network.open()
    assert isinstance(transport, Transport)
    assert transport.statistics() == TransportStatistics(0, 0, 0, 0)


async def test_delivery_on_the_right_key_only(network: Network) -> None:
    leader, f1, f2 = network.open(), network.open(), network.open()
    rec1, rec2 = Recorder(), Recorder()
    f1.subscribe(inbox_key(RUN, "f1"), rec1)
    f2.subscribe(inbox_key(RUN, "f2"), rec2)
    to_f1, to_f2 = data_key(RUN, "leader", "f1"), data_key(RUN, "leader", "f2")
    await route_up(leader, to_f1, rec1)
    await route_up(leader, to_f2, rec2)
    rec1.calls.clear()
    for i in range(3):
        leader.publish(to_f2, b"for f2 %d" % i)
        leader.publish(data_key("other-run", "leader", "f1"), b"other run")
    leader.publish(to_f1, b"marker")
    await rec1.wait(lambda calls: (to_f1, b"marker") in calls)
    assert rec1.calls == [(to_f1, b"marker")]
    await rec2.wait(lambda calls: (to_f2, b"for f2 2") in calls)
    assert all(key == to_f2 for key, _ in rec2.calls)


async def test_wildcard_inbox_matches_every_sender(network: Network) -> None:
    leader, f1, f2 = network.open(), network.open(), network.open()
    inbox, everything = Recorder(), Recorder()
    f1.subscribe(inbox_key(RUN, "f1"), inbox)
    f1.subscribe(f"lftrack/{RUN}/**", everything)
    from_leader, from_f2 = data_key(RUN, "leader", "f1"), data_key(RUN, "f2", "f1")
    await route_up(leader, from_leader, inbox)
    await route_up(f2, from_f2, inbox)
    await everything.wait(lambda calls: {from_leader, from_f2} <= {key for key, _ in calls})
    assert {key for key, _ in inbox.calls} == {from_leader, from_f2}
    assert all(payload == b"probe" for _, payload in inbox.calls)


async def test_handlers_run_on_the_loop_thread_never_inside_publish(network: Network) -> None:
    sender, receiver = network.open(), network.open()
    loop_thread = threading.get_ident()
    threads: list[int] = []
    remote, own = Recorder(), Recorder()

    def handler(rec: Recorder) -> Callable[[str, bytes], None]:
        def record(key: str, payload: bytes) -> None:
            threads.append(threading.get_ident())
            rec(key, payload)
        return record

    key = data_key(RUN, "leader", "f1")
    receiver.subscribe(key, handler(remote))
    sender.subscribe(key, handler(own))  # a transport also hears its own publications
    await route_up(sender, key, remote)  # both routes: its own can be up long before the remote one
    await route_up(sender, key, own)
    before = len(remote.calls), len(own.calls)
    sender.publish(key, b"x")
    assert (len(remote.calls), len(own.calls)) == before  # delivery is scheduled, not re-entrant
    for rec in (remote, own):
        await rec.wait(lambda calls: calls.count((key, b"x")) == 1)
    assert set(threads) == {loop_thread}


async def test_liveliness_appears_and_disappears_on_close(network: Network) -> None:
    early_watcher, agent = network.open(), network.open()
    early = Recorder()
    early_watcher.watch_tokens(alive_pattern(RUN), early)
    key = alive_key(RUN, "f1")
    agent.declare_token(key)
    agent.declare_token(key)  # idempotent
    await early.wait(lambda calls: (key, True) in calls)
    late_watcher, late = network.open(), Recorder()
    late_watcher.watch_tokens(alive_pattern(RUN), late)
    await late.wait(lambda calls: (key, True) in calls)  # history: reported though declared before
    agent.close()
    await early.wait(lambda calls: (key, False) in calls)
    await late.wait(lambda calls: (key, False) in calls)
    assert early.calls == [(key, True), (key, False)]
    assert late.calls == [(key, True), (key, False)]


async def test_shared_token_disappears_with_its_last_holder(network: Network) -> None:
    watcher, first, second = network.open(), network.open(), network.open()
    rec = Recorder()
    watcher.watch_tokens(alive_pattern(RUN), rec)
    shared, own = alive_key(RUN, "leader"), alive_key(RUN, "f1")
    first.declare_token(shared)  # released before `own` on close: same stream, same order
    first.declare_token(own)
    second.declare_token(shared)
    await rec.wait(lambda calls: {(shared, True), (own, True)} <= set(calls))
    first.close()
    await rec.wait(lambda calls: (own, False) in calls)
    assert (shared, False) not in rec.calls
    second.close()
    await rec.wait(lambda calls: (shared, False) in calls)
    assert rec.calls.count((shared, True)) == 1


async def test_statistics_count_messages_and_bytes(network: Network) -> None:
    sender, receiver = network.open(), network.open()
    rec = Recorder()
    key = data_key(RUN, "f1", "f2")
    receiver.subscribe(inbox_key(RUN, "f2"), rec)
    await route_up(sender, key, rec)
    out0, in0 = sender.statistics(), receiver.statistics()
    assert in0.delivered == len(rec.calls) and in0.bytes_in == 5 * len(rec.calls)
    payloads = [bytes(range(n)) for n in (1, 10, 100)]
    for payload in payloads:
        sender.publish(key, payload)
    await rec.wait(lambda calls: len(calls) == in0.delivered + len(payloads))
    out1, in1 = sender.statistics(), receiver.statistics()
    size = sum(map(len, payloads))
    assert (out1.published - out0.published, out1.bytes_out - out0.bytes_out) == (3, size)
    assert (in1.delivered - in0.delivered, in1.bytes_in - in0.bytes_in) == (3, size)
    assert (out1.delivered, out1.bytes_in, in1.published, in1.bytes_out) == (0, 0, 0, 0)


async def test_closed_transport_refuses_work_and_close_is_idempotent(network: Network) -> None:
    transport = network.open()
    key = data_key(RUN, "leader", "f1")
    transport.publish(key, b"before")
    transport.close()
    transport.close()
    with pytest.raises(ClosedTransportError):
        transport.publish(key, b"after")
    with pytest.raises(ClosedTransportError):
        transport.subscribe(key, Recorder())
    with pytest.raises(ClosedTransportError):
        transport.declare_token(alive_key(RUN, "leader"))
    with pytest.raises(ClosedTransportError):
        transport.watch_tokens(alive_pattern(RUN), Recorder())
    assert transport.statistics().published == 1


@pytest.mark.parametrize("bad", ["lftrack/x/*/f1", "lftrack//f1", "/lftrack", "lftrack/a?b"])
async def test_invalid_publish_keys_are_rejected(network: Network, bad: str) -> None:
    transport = network.open()
    with pytest.raises(InvalidKeyError):
        transport.publish(bad, b"x")
    assert transport.statistics().published == 0
