"""The agent's defences, one by one, without processes: bounded stamps and values, authenticated and consistent
starts, fresh run ids, bounded error details, payload sizes checked before copying, and what the report says."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.analysis.health import assess
from lftrack.agents.analysis.report import write_report
from lftrack.agents.cli import main
from lftrack.agents.compose import compose_file
from lftrack.agents.runtime.agent import cores_for
from lftrack.agents.runtime.coordinator import MAX_EVENTS, Coordinator
from lftrack.agents.runtime.guard import DEFAULT_BOUND, MessageGuard, guard_for, plausible_bound
from lftrack.agents.runtime.process import StartListener, StartPolicy
from lftrack.agents.runtime.results import network_statistics, security_summary
from lftrack.agents.runtime.shell import AgentShell
from lftrack.agents.simulate import ideal_run
from lftrack.scenarios import ScenarioError, scenario_spec
from lftrack.transport import keys
from lftrack.transport.base import OversizePayload
from lftrack.transport.errors import REJECT_REASONS, WireError, shown
from lftrack.transport.memory import MemoryBus
from lftrack.transport.wire import (
    Message,
    StartMessage,
    check_envelope,
    decode,
    decode_start,
    encode,
    encode_start,
)

RUN = "defences"
SCENARIO = scenarios.load("paper-first-order")
T0 = 1_800_000_000.0


def shell_of(agent: str = "f1", scenario: scenarios.Scenario = SCENARIO) -> AgentShell:
    core = cores_for(scenario, RUN)[agent]
    return AgentShell(core, run=RUN, record=lambda r: None, guard=guard_for(scenario))


def leader_msg(seq: int, stamp: float, x0: float = 0.0, u0: float = 0.0) -> bytes:
    return encode(Message(RUN, "leader", "f1", seq, stamp, {"x0": np.array([x0]), "u0": np.array([u0])}))


KEY = keys.data_key(RUN, "leader", "f1")


# -- stamps and values --------------------------------------------------------------------------------------------

def test_a_stamp_ahead_of_the_bound_is_refused_and_cannot_shadow_genuine_messages() -> None:
    shell = shell_of()
    shell.on_data(KEY, leader_msg(0, 1e300, x0=50.0), now=5.0)  # the attack of the issue
    shell.on_data(KEY, leader_msg(1, 5.0 + 1.01), now=5.0)  # just beyond max_future = 1 s
    shell.on_data(KEY, leader_msg(2, 5.0 + 0.99), now=5.0)  # within: a clock a little ahead
    shell.on_data(KEY, leader_msg(3, 6.0), now=6.0)  # genuine, newer
    stats = shell.statistics()
    assert stats.rejected == {"future": 2}
    assert stats.received == {"leader": 2}
    assert shell.core.mailbox["leader"].stamp == 6.0 and shell.core.ages(6.0)["leader"] == 0.0
    assert stats.rejected_from == {"leader": {"future": 2}}


def test_a_huge_finite_value_is_refused_and_the_follower_keeps_going() -> None:
    shell = shell_of()
    shell.on_data(KEY, leader_msg(0, 0.0, x0=1.7e308), now=0.0)
    shell.on_data(KEY, leader_msg(1, 0.0, u0=-1e20), now=0.0)
    assert shell.statistics().rejected == {"implausible": 2}
    assert all(shell.tick(k * 0.005, lambda key, payload: None) for k in range(200))
    assert math.isfinite(float(shell.core.last["u"][0]))


def test_the_plausibility_bound_covers_every_exchanged_value_of_a_working_run_many_times_over() -> None:
    for name in scenarios.shipped():
        sc = scenarios.load(name)
        bound = plausible_bound(sc)
        ts, _ = ideal_run(sc, dt=0.005, method="euler", duration=sc.duration, label="ideal")
        exchanged = set(sc.algorithm.shared) | set(sc.algorithm.leader_fields) | {"x"}
        largest = max(float(np.nanmax(np.abs(ts[q]))) for q in exchanged if q in ts)
        assert 0 < 3 * largest < bound, (name, largest, bound)
    # paper-first-order: |x(0)| <= 3; the leader reaches 2/(0.2 pi) = 3.18 and |u0| <= 1: 10 * (3 + 3.18) = 61.8
    assert plausible_bound(SCENARIO) == pytest.approx(10 * (3 + 2 / (0.2 * math.pi)), rel=1e-3)


def test_runtime_settings_of_the_guard(tmp_path: Path) -> None:
    data = scenario_spec(SCENARIO)
    data["runtime"].update(max_future=0.25, plausible=12.5)
    sc = scenarios.parse(data)
    assert guard_for(sc) == MessageGuard(0.25, 12.5)
    assert scenarios.parse(scenario_spec(sc)).runtime == sc.runtime  # round trip
    data["runtime"]["plausible"] = "auto"
    assert scenarios.parse(data).runtime.plausible is None
    data["network"] = {"clock_offset": {"f1": 0.3, "f2": -0.2}}
    assert guard_for(scenarios.parse(data)).max_future == pytest.approx(0.25 + 0.5)  # offsets are not attacks
    for bad in ({"max_future": 0}, {"max_future": "soon"}, {"plausible": -1.0}, {"plausible": "off"}):
        broken = scenario_spec(SCENARIO)
        broken["runtime"].update(bad)
        with pytest.raises(ScenarioError, match="runtime"):
            scenarios.parse(broken)
    assert MessageGuard().bound == DEFAULT_BOUND
    with pytest.raises(ValueError, match="max_future"):
        MessageGuard(max_future=math.nan)


def test_refusals_are_counted_per_claimed_link_with_a_bounded_set_of_senders() -> None:
    shell = shell_of()
    for k in range(50):  # made-up senders do not grow the table
        shell.on_data(f"lftrack/{RUN}/f{k + 100}/f1", b"\xc1", now=0.0)
    shell.on_data(keys.data_key(RUN, "f2", "f1"), b"\xc1", now=0.0)
    assert shell.statistics().rejected_from == {"other": {"malformed": 50}, "f2": {"malformed": 1}}


# -- bounded error details ----------------------------------------------------------------------------------------

def _nested(depth: int) -> bytes:
    return b"\x91" * depth + b"\xa1a"  # [[[...["a"]...]]]


@pytest.mark.parametrize("field", ["r", "s", "d", "n", "t", "f", "v"])
@pytest.mark.parametrize("depth", [10, 500, 1000, 1023, 1024, 5000])
def test_deeply_nested_fields_give_a_short_wire_error(field: str, depth: int) -> None:
    obj: dict[str, Any] = {"v": 1, "r": RUN, "s": "leader", "d": "f1", "n": 0, "t": 0.0, "f": {"x0": b"\0" * 8}}
    payload = b"\x87" + b"".join(msgpack.packb(k) + (_nested(depth) if k == field else msgpack.packb(v))
                                 for k, v in obj.items())
    with pytest.raises(WireError) as info:
        decode(payload, max_size=10**6)
    assert info.value.reason in REJECT_REASONS and len(info.value.detail) < 400


@pytest.mark.parametrize("depth", [500, 1000, 1023, 5000])
def test_deeply_nested_start_fields_give_a_short_wire_error(depth: int) -> None:
    payload = b"\x83" + msgpack.packb("t0") + _nested(depth) + msgpack.packb("duration") + msgpack.packb(1.0) \
        + msgpack.packb("speed") + msgpack.packb(1.0)
    with pytest.raises(WireError) as info:
        decode_start(payload, max_size=10**6)
    assert len(info.value.detail) < 400


def test_shown_is_bounded_and_never_recurses() -> None:
    deep: list[Any] = []
    for _ in range(100_000):
        deep = [deep]
    assert shown(deep) == "<list of 1>"
    assert shown("x" * 10_000).endswith("... (10000 long)") and len(shown("x" * 10_000)) < 80
    assert shown(b"\x00\x01") == repr(b"\x00\x01") and shown(3) == "3" and shown(None) == "None"
    assert len(shown(10**300)) < 80


def test_a_long_key_in_an_envelope_error_is_cut() -> None:
    msg = Message(RUN, "leader", "f1", 0, 0.0, {"x0": np.zeros(1), "u0": np.zeros(1)})
    with pytest.raises(WireError) as info:
        check_envelope(msg, key=f"lftrack/{RUN}/{'f' * 5000}/f1", run=RUN, me="f1", neighbours={"leader"})
    assert len(info.value.detail) < 400


# -- the start ----------------------------------------------------------------------------------------------------

TOKEN = b"a shared secret of the run"
START = StartMessage(T0, 30.0, 2.0)


def test_a_signed_start_is_taken_only_with_the_right_mac() -> None:
    signed = encode_start(START, token=TOKEN, run=RUN)
    assert decode_start(signed, token=TOKEN, run=RUN) == START
    assert decode_start(signed) == START  # a receiver without a token ignores the mac
    assert decode_start(encode_start(START)) == START
    for payload, token, run in ((encode_start(START), TOKEN, RUN),  # unsigned
                                (signed, b"another token", RUN),  # another run's token
                                (signed, TOKEN, "another-run"),  # the same token, another run
                                (encode_start(StartMessage(T0 + 1, 30.0, 2.0), token=TOKEN, run="x"), TOKEN, RUN)):
        with pytest.raises(WireError) as info:
            decode_start(payload, token=token, run=run)
        assert info.value.reason == "unauthorised"
    tampered = msgpack.unpackb(signed)
    tampered["t0"] += 60.0
    with pytest.raises(WireError, match="wrong mac"):
        decode_start(msgpack.packb(tampered), token=TOKEN, run=RUN)
    for mac in (None, b"short", "text", 3):
        bad = {**msgpack.unpackb(signed), "mac": mac}
        with pytest.raises(WireError) as info:
            decode_start(msgpack.packb(bad))
        assert info.value.reason == "type"


@pytest.mark.asyncio
async def test_the_start_policy_refuses_what_the_coordinator_would_not_send() -> None:
    started: asyncio.Future[StartMessage] = asyncio.get_running_loop().create_future()
    policy = StartPolicy(RUN, TOKEN, speed=2.0, duration=30.0)
    listener = StartListener("f1", started, policy=policy, wall=lambda: T0 - 1.0)
    key = keys.control_key(RUN)

    def signed(start: StartMessage) -> bytes:
        return encode_start(start, token=TOKEN, run=RUN)

    for payload in (encode_start(START),  # not signed
                    signed(StartMessage(T0, 30.0, 4.0)),  # another speed
                    signed(StartMessage(T0, 60.0, 2.0)),  # another duration
                    signed(StartMessage(T0 + 3600, 30.0, 2.0)),  # an hour ahead: the agents would idle
                    signed(StartMessage(T0 - 3600, 30.0, 2.0))):  # over an hour ago: a replay
        listener(key, payload)
    assert not started.done() and listener.rejected == {"unauthorised": 5}
    listener(key, signed(START))
    listener(key, signed(START))  # a repeat is fine
    listener(key, signed(StartMessage(T0 + 5, 30.0, 2.0)))  # a second coordinator, or a forged start
    assert started.result() == START and listener.rejected == {"unauthorised": 6}


@pytest.mark.asyncio
async def test_without_a_token_the_first_consistent_start_wins_and_conflicts_are_counted() -> None:
    started: asyncio.Future[StartMessage] = asyncio.get_running_loop().create_future()
    listener = StartListener("f1", started, policy=StartPolicy(RUN), wall=lambda: T0)
    key = keys.control_key(RUN)
    listener(key, encode_start(StartMessage(T0 - 7200, 30.0, 2.0)))  # a replayed start of a run that is over
    listener(key, encode_start(START))
    listener(key, encode_start(START, token=TOKEN, run=RUN))  # the same start, signed: the same start
    listener(key, encode_start(StartMessage(T0 + 2, 30.0, 2.0)))
    assert started.result() == START and listener.rejected == {"unauthorised": 2}


def test_the_coordinator_ignores_tokens_of_strangers_and_records_a_bounded_history() -> None:
    class Quiet:
        def declare_token(self, key: str) -> None: ...
        def watch_tokens(self, key: str, handler: Any) -> None: ...

    coordinator = Coordinator(Quiet(), RUN, SCENARIO.agent_ids, speed=1.0, duration=10.0, start_token=TOKEN)
    coordinator._on_token(keys.alive_key(RUN, "f99"), True)
    assert coordinator.present == set() and coordinator.events == []
    for k in range(MAX_EVENTS + 10):
        coordinator._on_token(keys.alive_key(RUN, "f1"), k % 2 == 0)
    assert len(coordinator.events) == MAX_EVENTS and coordinator.events_dropped == 10
    coordinator.t0 = T0
    assert decode_start(coordinator.start_payload(), token=TOKEN, run=RUN) == StartMessage(T0, 10.0, 1.0)


# -- run ids ------------------------------------------------------------------------------------------------------

def test_fresh_run_ids_and_one_data_plane_per_start() -> None:
    ids = {keys.new_run_id() for _ in range(1000)}
    assert len(ids) == 1000 and all(keys.validate_run_id(r) for r in ids)
    assert keys.data_run_id("demo", T0) == keys.data_run_id("demo", T0) == "demo-1800000000000"
    assert keys.data_run_id("demo", T0) != keys.data_run_id("demo", T0 + 0.001)
    assert len(keys.validate_run_id(keys.data_run_id("r" * 64, T0))) <= 64


def test_agent_and_collect_need_an_explicit_run_id(capsys: pytest.CaptureFixture[str],
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("LFTRACK_RUN", raising=False)
    assert main(["agent", "--scenario", "paper-first-order", "--id", "f1"]) == 2
    assert "needs the run id" in capsys.readouterr().err
    assert main(["collect", "--scenario", "paper-first-order"]) == 2
    assert "needs the run id" in capsys.readouterr().err
    monkeypatch.setenv("LFTRACK_RUN", "bad/id")
    assert main(["agent", "--scenario", "paper-first-order", "--id", "f1"]) == 2
    assert "invalid run id" in capsys.readouterr().err


def test_compose_takes_the_run_id_and_the_start_token_from_the_environment() -> None:
    text = compose_file("paper-first-order")
    assert text.count('--run, "${LFTRACK_RUN:-compose}"') == len(SCENARIO.agent_ids) + 1
    assert text.count('LFTRACK_START_TOKEN: "${LFTRACK_START_TOKEN:-}"') == 2
    assert "--run, fixed," in compose_file("paper-first-order", run="fixed")


# -- payload sizes ------------------------------------------------------------------------------------------------

def test_an_oversize_payload_stands_in_for_its_size_and_is_refused() -> None:
    big = OversizePayload(10**9)
    assert len(big) == 10**9 and bytes(big) == b"" and isinstance(big, bytes)
    shell = shell_of()
    shell.on_data(KEY, big, now=0.0)
    with pytest.raises(WireError) as info:
        decode_start(big)
    assert shell.statistics().rejected == {"oversize": 1} and info.value.reason == "oversize"


@pytest.mark.asyncio
async def test_zenoh_copies_no_oversize_payload_listens_on_loopback_and_bounds_its_queue() -> None:
    from lftrack.transport.zenoh_link import MAX_QUEUED, ZenohOptions, ZenohTransport, free_tcp_endpoint

    assert json.loads(ZenohOptions().build_config().get_json("listen/endpoints"))["peer"] == ["tcp/127.0.0.1:0"]
    endpoint = free_tcp_endpoint()
    loop = asyncio.get_running_loop()
    receiver = ZenohTransport.open(ZenohOptions(listen=[endpoint], max_payload=1000), loop)
    sender = ZenohTransport.open(ZenohOptions(connect=[endpoint], cfg=["listen/endpoints:[]"]), loop)
    try:
        got: list[bytes] = []
        receiver.subscribe("big/**", lambda key, payload: got.append(payload))
        deadline = time.monotonic() + 10
        while not got and time.monotonic() < deadline:
            sender.reliable_publish("big/probe", b"p")
            await asyncio.sleep(0.1)
        sender.reliable_publish("big/one", b"x" * 5_000_000)
        while len(got) < 2 or got[-1] == b"p":
            await asyncio.sleep(0.05)
            assert time.monotonic() < deadline
        assert type(got[-1]) is OversizePayload and len(got[-1]) == 5_000_000
        # a burst the loop cannot follow (it is blocked here): the oldest beyond MAX_QUEUED are dropped, counted
        got.clear()
        before = receiver.statistics()
        for k in range(3 * MAX_QUEUED):
            sender.reliable_publish("big/burst", k.to_bytes(4, "big"))
        time.sleep(2.0)  # blocks the loop on purpose: the zenoh threads keep receiving

        def arrived() -> int:
            now = receiver.statistics()
            return now.delivered + now.overflowed - before.delivered - before.overflowed

        while arrived() < 3 * MAX_QUEUED:
            await asyncio.sleep(0.05)
            assert time.monotonic() < deadline + 10, arrived()
        assert receiver.statistics().overflowed > 0
        burst = [int.from_bytes(p, "big") for p in got]
        assert burst == sorted(burst) and burst[-1] == 3 * MAX_QUEUED - 1  # order kept, the newest kept
    finally:
        sender.close()
        receiver.close()


# -- what the report says ---------------------------------------------------------------------------------------

def _records(rejected: dict[str, int], control: dict[str, int] | None = None) -> dict[str, list[dict[str, Any]]]:
    stats = {"k": "stats", "t": 1.0, "sent": {"f2": 10}, "received": {"leader": 10}, "rejected": rejected,
             "rejected_from": {"leader": rejected} if rejected else {}, "missed": 0, "stale": 0}
    recs: list[dict[str, Any]] = [{"k": "tick", "t": 0.0, "late": 0.0, "v": {}, "age": {}}, stats]
    if control:
        recs.append({"k": "event", "t": 1.0, "what": "control_rejected", "agent": "f1", "rejected": control})
    return {"f1": recs}


def test_the_security_summary_the_health_warning_and_the_report_section(tmp_path: Path) -> None:
    quiet = security_summary(network_statistics(_records({}), {"f1": 100.0}, 1.0))
    assert quiet == {"under_attack": False, "rejected_total": 0, "rejected": {}, "control_rejected": {},
                     "overflowed": 0, "by_link": {}}
    net = network_statistics(_records({"future": 2, "implausible": 1}, {"unauthorised": 4}), {"f1": 100.0}, 1.0)
    assert net["links"]["leader->f1"] == {"sent": 0, "received": 10, "rejected": {"future": 2, "implausible": 1},
                                          "lost": 0}
    sec = security_summary(net)
    assert sec["under_attack"] and sec["rejected_total"] == 7 and sec["control_rejected"] == {"unauthorised": 4}
    ts = {"t": np.linspace(0.0, 1.0, 11), "x": np.zeros((11, 1, 1)), "x0": np.zeros((11, 1))}
    metrics: dict[str, Any] = {"security": sec}
    metrics["health"] = assess(ts, metrics, {"followers": ["f1"]})
    (warning,) = [w for w in metrics["health"]["warnings"] if w["code"] == "under_attack"]
    assert "7 message(s) refused" in warning["message"] and "future 2" in warning["message"]
    assert "start: unauthorised 4" in warning["message"]
    report = write_report(tmp_path, metrics, {}).read_text()
    assert "**under_attack**" in report.split("## Run")[0]  # the Health section leads the report
    security = report.split("## Security")[1].split("##")[0]
    assert "- leader->f1: {'future': 2, 'implausible': 1}" in security and "{'unauthorised': 4}" in security
    quiet_metrics: dict[str, Any] = {"security": quiet}
    quiet_metrics["health"] = assess(ts, quiet_metrics, {"followers": ["f1"]})
    assert all(w["code"] != "under_attack" for w in quiet_metrics["health"]["warnings"])
    assert "Nothing refused" in write_report(tmp_path, quiet_metrics, {}).read_text()


def test_a_virtual_run_of_agents_alone_is_not_under_attack() -> None:
    from lftrack.agents.runtime.virtual import simulate_virtual, summarize

    sc = dataclasses.replace(SCENARIO, duration=3.0)
    run = simulate_virtual(sc, duration=3.0, progress=False)
    _, metrics = summarize(sc, run.records, duration=3.0)
    assert metrics["security"]["under_attack"] is False


def test_the_memory_bus_delivers_through_the_same_shell_checks() -> None:
    class Now:
        def call_soon(self, cb: Any) -> None:
            cb()

        def call_later(self, delay: float, cb: Any) -> None:
            cb()

    bus = MemoryBus(Now())
    shell = shell_of()
    bus.connect("f1").subscribe(shell.inbox_key, lambda key, payload: shell.on_data(key, payload, 0.0))
    bus.connect("evil").publish(KEY, leader_msg(0, 1e300))
    assert shell.statistics().rejected == {"future": 1}
