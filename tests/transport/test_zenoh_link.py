"""Zenoh specifics: config building, endpoints, QoS paths, clean exit, import discipline."""

from __future__ import annotations

import ast
import asyncio
import json
import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest
from transport_testkit import Recorder

from lftrack.transport.base import OversizePayload
from lftrack.transport.errors import BrokenTransportError, ClosedTransportError
from lftrack.transport.keys import alive_key, alive_pattern, data_key, inbox_key
from lftrack.transport.zenoh_link import (
    DEFAULT_ZENOH_RUNTIME,
    TUNED_CONFIG,
    ZenohOptions,
    ZenohTransport,
    _Estimate,
    free_tcp_endpoint,
)

REPO = Path(__file__).resolve().parents[2]


def get(config: Any, key: str) -> Any:
    """A config value, decoded (``Config.get_json`` returns JSON text)."""
    return json.loads(config.get_json(key))


def test_tuned_defaults_then_flags_then_cfg_overrides() -> None:
    options = ZenohOptions(
        connect=["tcp/127.0.0.1:7447"], listen=["tcp/127.0.0.1:0"], cfg=["transport/link/tx/lease:5000"]
    )
    config = options.build_config()
    assert get(config, "scouting/multicast/enabled") is False
    assert get(config, "scouting/delay") == int(TUNED_CONFIG["scouting/delay"])
    assert get(config, "transport/link/tx/lease") == 5000  # --cfg wins over the tuned value
    assert get(config, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get(config, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert get(config, "mode") == "peer"
    assert get(config, "connect/retry")["period_init_ms"] == 250


def test_config_file_replaces_the_tuned_defaults(tmp_path: Path) -> None:
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "peer", scouting: { delay: 777 } }  // a JSON5 comment\n')
    config = ZenohOptions(mode="client", config_file=str(path)).build_config()
    assert get(config, "scouting/delay") == 777
    assert get(config, "transport/link/tx/lease") == 10000  # zenoh's default, not ours
    assert get(config, "mode") == "client"  # explicit flags still apply


@pytest.mark.parametrize(
    ("options", "match"),
    [
        (ZenohOptions(mode="router"), "mode must be"),  # type: ignore[arg-type]
        (ZenohOptions(cfg=["no-colon"]), "KEY:VALUE"),
        (ZenohOptions(cfg=["no/such/key:1"]), "unknown key"),
        (ZenohOptions(listen=["bogus"]), "listen/endpoints"),
        (ZenohOptions(config_file="/nonexistent/z.json5"), "cannot load"),
    ],
)
def test_bad_options_raise_value_error(options: ZenohOptions, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        options.build_config()


@pytest.mark.asyncio
async def test_open_failure_is_a_broken_transport_error() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        options = ZenohOptions(listen=[f"tcp/127.0.0.1:{busy.getsockname()[1]}"])
        with pytest.raises(BrokenTransportError, match="Address already in use"):
            ZenohTransport.open(options, asyncio.get_running_loop())


def test_free_tcp_endpoint_is_bindable() -> None:
    endpoint = free_tcp_endpoint()
    assert endpoint.startswith("tcp/127.0.0.1:")
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", int(endpoint.rsplit(":", 1)[1])))


def test_zenoh_runtime_default_is_exported() -> None:
    assert os.environ.get("ZENOH_RUNTIME")  # set by us, or by the user before import
    assert "worker_threads" in DEFAULT_ZENOH_RUNTIME


@pytest.mark.asyncio
@pytest.mark.timeout(30)
async def test_reliable_publish_reaches_subscribers() -> None:
    loop = asyncio.get_running_loop()
    endpoint = free_tcp_endpoint()
    a = ZenohTransport.open(ZenohOptions(listen=[endpoint]), loop)
    b = ZenohTransport.open(ZenohOptions(listen=[free_tcp_endpoint()], connect=[endpoint]), loop)
    try:
        rec = Recorder()
        b.subscribe(inbox_key("z", "f1"), rec)
        key = data_key("z", "leader", "f1")
        await rec.wait(lambda calls: bool(calls), poke=lambda: a.reliable_publish(key, b"telemetry"))
        assert rec.calls[0] == (key, b"telemetry")
        assert a.statistics().published >= 1
    finally:
        a.close()
        b.close()


@pytest.mark.asyncio
@pytest.mark.timeout(30)
async def test_a_session_delivers_to_its_own_subscribers() -> None:
    """What an agent host relies on: hosted neighbours hear each other through their one session."""
    t = ZenohTransport.open(ZenohOptions(listen=[free_tcp_endpoint()]), asyncio.get_running_loop())
    try:
        rec = Recorder()
        t.subscribe(inbox_key("z", "f1"), rec)
        key = data_key("z", "leader", "f1")
        await rec.wait(lambda calls: bool(calls), poke=lambda: t.publish(key, b"estimate"))
        assert rec.calls[0] == (key, b"estimate")
    finally:
        t.close()


@pytest.mark.asyncio
@pytest.mark.timeout(30)
async def test_a_put_heard_by_its_own_session_is_delivered_later_without_waking_the_loop(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Zenoh runs a session's own subscribers inside ``put``, on the loop's thread: the handler still runs later
    (never inside ``publish``), and the hand-off is a plain ``call_soon``, not a write to the loop's self-pipe."""
    loop = asyncio.get_running_loop()
    t = ZenohTransport.open(ZenohOptions(listen=[free_tcp_endpoint()]), loop)
    woken: list[object] = []
    threadsafe = loop.call_soon_threadsafe
    monkeypatch.setattr(loop, "call_soon_threadsafe", lambda *a: (woken.append(a[0]), threadsafe(*a))[1])
    try:
        rec = Recorder()
        t.subscribe(inbox_key("z", "f1"), rec)
        key = data_key("z", "leader", "f1")
        await rec.wait(lambda calls: bool(calls), poke=lambda: t.publish(key, b"estimate"))
        for n in range(5):
            before = len(rec.calls)
            t.publish(key, b"again %d" % n)
            assert len(rec.calls) == before  # not inside publish
            await rec.wait(lambda calls, before=before: len(calls) > before)
        assert rec.calls[-1] == (key, b"again 4")
        assert not [f for f in woken if getattr(f, "__qualname__", "") == "_Inbox._drain"]
    finally:
        t.close()


@pytest.mark.asyncio
@pytest.mark.timeout(30)
async def test_shares_of_a_session_hold_their_own_tokens_and_subscriptions() -> None:
    """Seen from another session (a coordinator, a remote agent), each share behaves as a process of its own:
    its token appears, and goes when the share closes while the session and the other shares live on."""
    loop = asyncio.get_running_loop()
    endpoint = free_tcp_endpoint()
    host = ZenohTransport.open(ZenohOptions(listen=[endpoint]), loop)
    other = ZenohTransport.open(ZenohOptions(listen=[free_tcp_endpoint()], connect=[endpoint]), loop)
    f1, f2 = host.share(), host.share()
    try:
        tokens, inbox1, inbox2 = Recorder(), Recorder(), Recorder()
        other.watch_tokens(alive_pattern("z"), tokens)
        f1.declare_token(alive_key("z", "f1"))
        f2.declare_token(alive_key("z", "f2"))
        await tokens.wait(lambda calls: {(alive_key("z", a), True) for a in ("f1", "f2")} <= set(calls))
        f1.subscribe(inbox_key("z", "f1"), inbox1)
        f2.subscribe(inbox_key("z", "f2"), inbox2)
        await inbox1.wait(lambda calls: bool(calls), poke=lambda: other.publish(data_key("z", "leader", "f1"), b"a"))
        await inbox2.wait(lambda calls: bool(calls), poke=lambda: f1.publish(data_key("z", "f1", "f2"), b"b"))
        assert {c[1] for c in inbox1.calls} == {b"a"} and {c[1] for c in inbox2.calls} == {b"b"}
        assert f1.statistics().published >= 1 and host.statistics().published == 0  # counters per share
        f1.close()
        await tokens.wait(lambda calls: (alive_key("z", "f1"), False) in calls)
        assert (alive_key("z", "f2"), False) not in tokens.calls
        seen = len(inbox2.calls)
        await inbox2.wait(lambda calls: len(calls) > seen, poke=lambda: other.publish(data_key("z", "leader", "f2"),
                                                                                      b"c"))
        with pytest.raises(ClosedTransportError):
            f1.publish(data_key("z", "f1", "f2"), b"x")
    finally:
        f1.close()
        f2.close()
        host.close()
        other.close()


@pytest.mark.asyncio
@pytest.mark.timeout(60)
async def test_estimates_inside_a_session_skip_the_wire_while_no_subscriber_elsewhere_matches() -> None:
    """Hosted neighbours: an estimate for a subscription of the same session is handed over without a zenoh put
    (same key, same bytes, delivered once, never inside ``publish``); it goes on the wire as soon as another
    session subscribes to its key, and stops when that subscriber is gone. A closed share hears nothing more."""
    loop = asyncio.get_running_loop()
    endpoint = free_tcp_endpoint()
    host = ZenohTransport.open(ZenohOptions(listen=[endpoint], max_payload=64), loop)
    f1, f2 = host.share(), host.share()
    other = ZenohTransport.open(ZenohOptions(listen=[free_tcp_endpoint()], connect=[endpoint]), loop)
    key = data_key("z", "f1", "f2")
    try:
        inbox, tap = Recorder(), Recorder()
        f2.subscribe(inbox_key("z", "f2"), inbox)
        f1.publish(key, b"first")
        assert inbox.calls == []  # not inside publish
        await inbox.wait(lambda calls: bool(calls))
        assert inbox.calls == [(key, b"first")]
        estimate = f1._res.publishers[key]
        assert estimate.remote is False and estimate.wanted()  # no subscriber elsewhere, but not settled yet
        await asyncio.sleep(_Estimate.SETTLE)
        assert not estimate.wanted()  # settled: no put

        other.subscribe("lftrack/z/**", tap)  # a tap on every stream of the run, in another session
        await tap.wait(lambda calls: bool(calls), poke=lambda: f1.publish(key, b"seen"))
        assert f1._res.publishers[key].remote is True
        assert set(tap.calls) == {(key, b"seen")}
        assert inbox.calls[1:] == [(key, b"seen")] * (len(inbox.calls) - 1)  # once per publish, never twice
        assert len(inbox.calls) - 1 == f1.statistics().published - 1

        other.close()
        deadline = time.monotonic() + 20
        while f1._res.publishers[key].remote and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        assert f1._res.publishers[key].remote is False
        heard = len(inbox.calls)
        f1.publish(key, bytes(65))  # over max_payload: the subscriber gets its size only, as from the wire
        await inbox.wait(lambda calls: len(calls) > heard)
        assert isinstance(inbox.calls[-1][1], OversizePayload) and inbox.calls[-1][1].size == 65

        f2.close()
        heard = len(inbox.calls)
        f1.publish(key, b"after")
        await asyncio.sleep(0.2)
        assert len(inbox.calls) == heard
        host.close()  # the session's owner: its shares can no longer talk, not even to each other
        with pytest.raises(BrokenTransportError, match="session is closed"):
            f1.publish(key, b"gone")
    finally:
        for t in (f1, f2, other, host):
            t.close()


@pytest.mark.asyncio
@pytest.mark.timeout(60)
async def test_a_fresh_client_sessions_first_estimates_reach_a_subscriber_behind_the_router() -> None:
    """In client mode the router tells a new publisher about matching subscribers a few ms after it is declared
    (until then the status says none): the estimates of a host's first tick must go on the wire all the same."""
    loop = asyncio.get_running_loop()
    endpoint = free_tcp_endpoint()
    router = ZenohTransport.open(ZenohOptions(listen=[endpoint], cfg=['mode:"router"']), loop)
    client = ZenohOptions(mode="client", connect=[endpoint], cfg=["listen/endpoints:[]"])
    sub, pub = ZenohTransport.open(client, loop), ZenohTransport.open(client, loop)
    try:
        inbox = Recorder()
        sub.subscribe(inbox_key("z", "f2"), inbox)
        await asyncio.sleep(1.0)  # the subscription has reached the router
        sent = {data_key("z", f"f{k}", "f2"): b"first %d" % k for k in range(3, 33)}  # 30 new keys at once
        for key, payload in sent.items():
            pub.publish(key, payload)
        await inbox.wait(lambda calls: len(calls) >= len(sent))
        assert sorted(inbox.calls) == sorted(sent.items())
    finally:
        for t in (pub, sub, router):
            t.close()


EXIT_SCRIPT = """
import asyncio
from lftrack.transport.zenoh_link import ZenohOptions, ZenohTransport, free_tcp_endpoint

async def main():
    t = ZenohTransport.open(ZenohOptions(listen=[free_tcp_endpoint()]), asyncio.get_running_loop())
    t.subscribe("lftrack/**", lambda key, payload: None)
    t.watch_tokens("lftrack/**", lambda key, alive: None)
    t.declare_token("lftrack/x/alive/f1")
    return t  # never closed: the exit hook must do it

kept = asyncio.run(main())
print("done", flush=True)
"""


@pytest.mark.timeout(60)
def test_process_with_open_subscriber_exits_promptly() -> None:
    start = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(EXIT_SCRIPT)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "done"
    assert time.monotonic() - start < 20


def test_only_zenoh_link_imports_zenoh() -> None:
    importers = []
    for path in sorted((REPO / "transport").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            if any(name == "zenoh" or name.startswith("zenoh.") for name in names):
                importers.append(path.name)
    assert set(importers) == {"zenoh_link.py"}


def test_free_ports_are_outside_the_ephemeral_range_and_never_repeat(monkeypatch: pytest.MonkeyPatch) -> None:
    """An agent's listen port comes from free_port: a port from bind(0) was taken by an outgoing connection's
    source port before the agent could bind it ("Address already in use", the agent died before its run)."""
    from lftrack.transport import zenoh_link

    low, high = zenoh_link._ephemeral_range()
    ports = [zenoh_link.free_port() for _ in range(300)]
    assert len(set(ports)) == len(ports)
    assert all(not low <= p <= high for p in ports), (low, high)
    with socket.socket() as sock:  # still free: nobody took it while it was chosen
        sock.bind(("127.0.0.1", ports[-1]))
    assert zenoh_link.free_tcp_endpoint().startswith("tcp/127.0.0.1:")
    monkeypatch.setattr(zenoh_link, "_ephemeral_range", lambda: (1024, 65_535))  # nothing outside: bind(0),
    fallback = zenoh_link.free_port()  # which the kernel takes from its real range
    assert low <= fallback <= high and fallback not in ports


def test_a_free_port_on_an_address_this_machine_lacks_says_so() -> None:
    """Not "no free TCP port" after 200 binds that could never work. (No unknown host name here: resolving one
    would ask a DNS server, traffic off this machine.)"""
    from lftrack.transport import zenoh_link

    with pytest.raises(OSError, match=r"cannot listen on '192\.0\.2\.1'"):  # TEST-NET-1: nobody's address
        zenoh_link.free_port("192.0.2.1")
    assert 0 < zenoh_link.free_port("localhost") < 65_536  # a name (from /etc/hosts), resolved once
