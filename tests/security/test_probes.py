"""Attack probes against ``lftrack run paper-first-order``, over real processes on loopback, defaults on.

Each probe runs the scenario as its own ``lftrack run`` (200 Hz agents, 40 simulated s at speed 2), attacks it from
a plain zenoh-python peer connected to the agents' endpoints (:mod:`attack_kit`) at t = 24 s, inside the 20 s tail
window, and checks what holds at any machine load:

- every forged message is counted, under the reason it was sent to provoke, at the agent it was sent to, and
  nowhere else (exact, unless the receiver fell behind and its bounded queue dropped samples unread, which are
  counted as ``overflowed``);
- no forged value was used: the target kept no more messages of a sender than the sender sent, and no mailbox
  value was ever stamped ahead of its receiver by more than ``max_future``;
- the run completes: every agent exits 0 and ticks to the end, none diverged, the run directory says
  ``complete``.

Tracking is printed, not asserted: a run's tail error in real time depends on the machine as much as on the
attack (a tick that comes late integrates the sliding-mode observers over a long step, the adaptive gains jump and
never come down). With other suites on the same two cores (load 6-8), unattacked runs measured 1.0-2.6x the
virtual run's tail error at f1; the numbers printed here (``-s``) are for the issue's notes. Since no forged value
is used, the agents computed with genuine inputs only, whatever the tail error. On a machine so loaded that the
run itself broke down (ticks seconds late, so its own estimates beyond the plausible bound and refused, queues
overflowing), a probe whose counts are off is tried again, up to :data:`ATTEMPTS` times.

The attack itself runs in this process, on the same two cores as the agents (on a network it would be another
machine); the flood's attacker runs in its own process at nice 19.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from attack_kit import ATTACK_AT, DURATION, SCENARIO, Attacker, LiveRun

from lftrack import scenarios
from lftrack.agents.runtime.guard import guard_for
from lftrack.agents.runtime.telemetry import read_records
from lftrack.agents.runtime.virtual import simulate_virtual, summarize
from lftrack.transport import keys
from lftrack.transport.wire import Message, StartMessage, encode, encode_start

pytestmark = [pytest.mark.integration, pytest.mark.timeout(600)]

ATTEMPTS = 3
BROKEN = 5.0  # x virtual time: a run the machine broke (see probe)
SC = scenarios.load(SCENARIO)
GUARD = guard_for(SC, DURATION)
FOLLOWERS = SC.graph.ids


def leader_payload(run: str, seq: int, stamp: float, x0: float = 0.0, u0: float = 0.0, dst: str = "f1") -> bytes:
    return encode(Message(run, "leader", dst, seq, stamp, {"x0": np.array([x0]), "u0": np.array([u0])}))


def follower_payload(run: str, src: str, dst: str, seq: int, stamp: float, value: float) -> bytes:
    return encode(Message(run, src, dst, seq, stamp, {q: np.array([value]) for q in SC.algorithm.shared}))


def tail(metrics: dict[str, Any]) -> dict[str, float]:
    return {f: float(e) for f, e in metrics["tracking"]["tail_max_per_follower"].items()}


def disturbed(out: Path, window: tuple[float, float] = (math.inf, math.inf), limit: float = 0.1) -> dict[str, float]:
    """Per agent, its latest tick (wall s late) outside ``window`` (simulated s), where over ``limit`` (reported)."""
    worst = {}
    for agent in SC.agent_ids:
        late = [r["late"] for r in read_records(out / "agents" / f"{agent}.telemetry")
                if r["k"] == "tick" and not window[0] <= r["t"] <= window[1]]
        if late and max(late) > limit:
            worst[agent] = round(max(late), 3)
    return worst


@pytest.fixture(scope="module")
def reference() -> dict[str, float]:
    """Per follower, the tail error of the scenario in virtual time, same duration."""
    virtual = simulate_virtual(SC, duration=DURATION, progress=False)
    _, vm = summarize(SC, virtual.records, duration=DURATION)
    return tail(vm)


def test_an_unattacked_run_refuses_nothing(tmp_path: Path, reference: dict[str, float]) -> None:
    """The baseline of the probes: a run of lftrack's own agents refuses nothing and is not flagged."""
    live = LiveRun(tmp_path / "run").start()
    try:
        metrics = live.wait()
    finally:
        live.kill()
    assert metrics["security"] == {"under_attack": False, "rejected_total": 0, "rejected": {},
                                   "control_rejected": {}, "overflowed": metrics["security"]["overflowed"],
                                   "by_link": {}}
    assert all(w["code"] != "under_attack" for w in metrics["health"]["warnings"])
    assert_completed(tmp_path / "run", metrics)
    got = tail(metrics)
    print(f"unattacked: tail errors x{({f: round(got[f] / reference[f], 2) for f in FOLLOWERS})} of virtual time; "
          f"late ticks {disturbed(tmp_path / 'run') or 'none'}")


def attacked(out: Path, attack: Callable[[Attacker, str], Any], *, at: float = ATTACK_AT,
             run: str | None = None) -> tuple[dict[str, Any], Any, Attacker, tuple[float, float]]:
    """One run under ``attack(attacker, data_run)`` at simulated time ``at``: its metrics, the attack's result,
    the attacker, and the attack's window (simulated s, from its start to 3 s after its end)."""
    live = LiveRun(out, run=run).start()
    try:
        attacker = Attacker(list(live.endpoints().values()))
        try:
            data_run = attacker.data_run()
            start = attacker.wait_sim(at)
            result = attack(attacker, data_run)
            window = (start, attacker.sim_now() + 3.0)
            attacker.delivered()  # every put is at its agent: counts below are exact
        finally:
            attacker.close(linger=0.0)
        metrics = live.wait()
    finally:
        live.kill()
    return metrics, result, attacker, window


def overloaded(metrics: dict[str, Any], ratio: dict[str, float]) -> bool:
    """The machine broke the run down: ticks late (the health warnings say so) or tracking far off."""
    late = {"late_ticks", "late_substeps", "diverged"} & {w["code"] for w in metrics["health"]["warnings"]}
    return bool(late) or max(ratio.values()) > BROKEN


def assert_completed(out: Path, metrics: dict[str, Any], after: float = DURATION / 2) -> None:
    """The run ended as a run should: every agent exited 0 (it ran to the end of the run: an agent stopped early
    exits 3, one that diverged 4), wrote no divergence and ticked after ``after`` (simulated s: the attack's
    start)."""
    assert json.loads((out / "status.json").read_text())["state"] == "complete"
    assert set(metrics["launcher"]["exit_codes"].values()) == {0}, metrics["launcher"]["exit_codes"]
    for agent in SC.agent_ids:
        records = read_records(out / "agents" / f"{agent}.telemetry")
        assert not any(r.get("what") == "diverged" for r in records if r["k"] == "event"), agent
        last = max(r["t"] for r in records if r["k"] == "tick")
        assert last > after, (agent, last, after)


def probe(out: Path, attack: Callable[[Attacker, str], Any], check: Callable[[Path, dict[str, Any], Any], None],
          reference: dict[str, float], name: str, *, run: str | None = None) -> None:
    """Attack a run, ``check(out, metrics, result)`` its counts, and that it completed (the module docstring)."""
    for attempt in range(ATTEMPTS):
        here = out / f"attempt{attempt}"
        metrics, result, _, window = attacked(here, attack, run=run)
        got = tail(metrics)
        ratio = {f: round(got[f] / reference[f], 2) for f in FOLLOWERS}
        print(f"{name}, attempt {attempt}: tail errors x{ratio} of virtual time; late ticks outside the attack "
              f"{disturbed(here, window) or 'none'}")
        try:
            check(here, metrics, result)
        except AssertionError:
            if overloaded(metrics, ratio) and attempt < ATTEMPTS - 1:
                print(f"{name}, attempt {attempt}: the machine broke the run down (health "
                      f"{[w['code'] for w in metrics['health']['warnings']]}, x{max(ratio.values())}); again")
                continue
            raise
        assert_completed(here, metrics, after=window[0])
        return


def assert_only(metrics: dict[str, Any], link: str, expected: dict[str, int]) -> None:
    """Every refusal of the run is ``expected`` on ``link`` (``src->dst``), and nothing else was refused.

    Exact, unless the receiver fell so far behind that its queue dropped samples unread (``overflowed``): then
    up to that many fewer were refused (they were dropped before being read)."""
    sec = metrics["security"]
    assert sec["under_attack"] is True
    dst = link.split("->")[1]
    slack = metrics["network"]["agents"][dst]["overflowed"]
    assert set(sec["by_link"]) == {link}, sec
    got = sec["by_link"][link]
    assert set(got) == set(expected) and all(expected[r] - slack <= got[r] <= expected[r] for r in expected), sec
    for agent, stats in metrics["network"]["agents"].items():
        assert stats["rejected"] == (got if agent == dst else {}), agent


def assert_only_refused(metrics: dict[str, Any], dst: str, expected: dict[str, int]) -> None:
    """``dst`` refused ``expected`` (reason: count), exactly unless its queue dropped samples unread."""
    stats = metrics["network"]["agents"][dst]
    got, slack = stats["rejected"], stats["overflowed"]
    assert set(got) == set(expected), (dst, got, expected)
    assert all(expected[r] - slack <= got[r] <= expected[r] for r in expected), (dst, got, expected, slack)


def assert_no_forged_value_used(out: Path, metrics: dict[str, Any], dst: str) -> None:
    net = metrics["network"]
    for src, kept in net["agents"][dst]["received"].items():
        assert kept <= net["links"][f"{src}->{dst}"]["sent"], (src, dst)  # forged messages are not kept
    ticks = [r for r in read_records(out / "agents" / f"{dst}.telemetry") if r["k"] == "tick"]
    worst = min(age for r in ticks for age in r["age"].values())
    assert worst >= -GUARD.max_future, worst  # no value from the future was ever in the mailbox


def test_forged_leader_with_a_future_stamp(tmp_path: Path, reference: dict[str, float]) -> None:
    """The issue's attack: x0 = 50 stamped 1e300 made f1 ignore the leader for good. Now: refused, 'future'."""
    def attack(a: Attacker, run: str) -> int:
        now = a.sim_now()
        stamps = [1e300, now + 1e6, now + 5.0, now + 1.5, *(now + 2.0 + k for k in range(96))]
        for k, stamp in enumerate(stamps):
            a.put(keys.data_key(run, "leader", "f1"), leader_payload(run, 10**9 + k, stamp, x0=50.0))
        return len(stamps)

    def check(out: Path, metrics: dict[str, Any], sent: int) -> None:
        assert_only(metrics, "leader->f1", {"future": sent})
        assert_no_forged_value_used(out, metrics, "f1")

    probe(tmp_path, attack, check, reference, "forged leader, future stamp")


def test_forged_follower_links(tmp_path: Path, reference: dict[str, float]) -> None:
    """f2 -> f1 forged with a future stamp ('future'), f4 -> f1 (not a neighbour of f1 in the ring), and a key
    that says f5 with a payload that says f2 ('key_mismatch')."""
    def attack(a: Attacker, run: str) -> int:
        now = a.sim_now()
        for k in range(50):
            a.put(keys.data_key(run, "f2", "f1"), follower_payload(run, "f2", "f1", 10**9 + k, now + 100.0, 50.0))
            a.put(keys.data_key(run, "f4", "f1"), follower_payload(run, "f4", "f1", k, now, 0.0))
            a.put(keys.data_key(run, "f5", "f1"), follower_payload(run, "f2", "f1", k, now, 0.0))
        return 50

    def check(out: Path, metrics: dict[str, Any], n: int) -> None:
        sec = metrics["security"]
        assert sec["by_link"] == {"f2->f1": {"future": n}, "other->f1": {"not_neighbour": n},
                                  "f5->f1": {"key_mismatch": n}}, sec
        assert sec["rejected"] == {"future": n, "key_mismatch": n, "not_neighbour": n}
        assert_no_forged_value_used(out, metrics, "f1")

    probe(tmp_path, attack, check, reference, "forged follower links")


def test_one_huge_finite_value(tmp_path: Path, reference: dict[str, float]) -> None:
    """x0 = 1.7e308 (finite) on time killed the formation (overflow, non-finite estimates). Now: 'implausible'."""
    def attack(a: Attacker, run: str) -> int:
        now = a.sim_now()
        for k, (x0, u0) in enumerate([(1.7e308, 0.0), (0.0, -1.7e308), (1e20, 0.0), (-GUARD.bound * 1.01, 0.0)]):
            a.put(keys.data_key(run, "leader", "f1"), leader_payload(run, 10**9 + k, now, x0=x0, u0=u0))
        return 4

    def check(out: Path, metrics: dict[str, Any], n: int) -> None:
        assert_only(metrics, "leader->f1", {"implausible": n})
        assert_no_forged_value_used(out, metrics, "f1")
        agents = metrics["network"]["agents"].values()
        assert not any(e["what"] == "diverged" for a in agents for e in a["events"])

    probe(tmp_path, attack, check, reference, "huge finite value")


def test_forged_start_race(tmp_path: Path, reference: dict[str, float]) -> None:
    """Forged starts on the control key from before the launcher's until well into the run: the agents take the
    launcher's (signed with the run's token) and refuse every forged one, 'unauthorised'."""
    out = tmp_path / "run"
    live = LiveRun(out).start()
    forged = 0
    try:
        endpoints = live.endpoints()
        run = live.run_id()  # in the agents' command lines, for any local user to read
        control = keys.control_key(run)
        with Attacker(list(endpoints.values())) as a:
            deadline = time.monotonic() + 60
            while a.sim_now() < 2.0 and time.monotonic() < deadline:  # race the launcher's start, then go on
                now = time.time()
                for start in (StartMessage(now + 0.5, DURATION, 2.0), StartMessage(now + 3.0, DURATION, 2.0),
                              StartMessage(now + 0.2, 5.0, 2.0)):
                    a.put(control, encode_start(start))  # unsigned
                    a.put(control, encode_start(start, token=b"guessed", run=run))  # a wrong token
                    forged += 2
                time.sleep(0.02)
        metrics = live.wait()
    finally:
        live.kill()
    starts = {a: [r for r in read_records(out / "agents" / f"{a}.telemetry") if r.get("what") == "start"]
              for a in SC.agent_ids}
    assert {s[0]["t0"] for s in starts.values()} == {metrics["launcher"]["t0"]}  # all took the launcher's
    assert all(len(s) == 1 and s[0]["signed"] for s in starts.values())
    sec = metrics["security"]
    assert set(sec["control_rejected"]) == {"unauthorised"} and sec["rejected"] == {}
    for agent, stats in metrics["network"]["agents"].items():
        assert 0 < stats["control_rejected"]["unauthorised"] <= forged, agent  # each refused what reached it
    assert_completed(out, metrics)
    got = tail(metrics)
    print(f"forged start race: {forged} forged starts; refused per agent "
          f"{({a: s['control_rejected'] for a, s in metrics['network']['agents'].items()})}; tail errors "
          f"x{({f: round(got[f] / reference[f], 2) for f in FOLLOWERS})} of virtual time")


def test_replay_from_a_previous_run_with_the_same_explicit_id(tmp_path: Path, reference: dict[str, float]) -> None:
    """Run A and run B share ``--run probe-replay``. A's recorded estimates replayed into B: on A's keys nobody
    listens (B's estimates flow under B's own data run id); re-keyed onto B's keys, they fail the envelope
    check ('key_mismatch'), every one of them."""
    run_id = "probe-replay"
    a_metrics, a_run, recorder, _ = attacked(tmp_path / "a", lambda a, run: run, at=10.0, run=run_id)
    recorded = [(k, p) for k, p in recorder.captured(lambda k: k.startswith(f"lftrack/{a_run}/"))
                if keys.parse_data_key(k)[2] in ("f1", "f3")][:1500]
    assert len(recorded) > 500 and a_metrics["security"]["under_attack"] is False

    def replay(a: Attacker, run: str) -> dict[str, int]:
        assert run != a_run and run.startswith(run_id)
        counts = {"f1": 0, "f3": 0}
        for key, payload in recorded:
            _, src, dst = keys.parse_data_key(key)
            a.put(key, payload)  # as recorded
            a.put(keys.data_key(run, src, dst), payload)  # onto this run's keys
            counts[dst] += 1
        return counts

    def check(out: Path, metrics: dict[str, Any], counts: dict[str, int]) -> None:
        for dst, n in counts.items():
            assert_only_refused(metrics, dst, {"key_mismatch": n})
            assert_no_forged_value_used(out, metrics, dst)
        others = {a: s["rejected"] for a, s in metrics["network"]["agents"].items() if a not in counts}
        assert set(metrics["security"]["rejected"]) == {"key_mismatch"} and not any(others.values()), others

    probe(tmp_path / "b", replay, check, reference, "replay, same run id", run=run_id)


def _nested(depth: int) -> bytes:
    return b"\x91" * depth + b"\xa1a"


def test_deeply_nested_payloads(tmp_path: Path, reference: dict[str, float]) -> None:
    """~1 KB payloads nested 1000 deep in run/src/dst/seq raised RecursionError inside decode. Now: each one a
    WireError ('type'), counted; the agent carries on."""
    def attack(a: Attacker, run: str) -> int:
        base = {"v": 1, "r": run, "s": "leader", "d": "f1", "n": 0, "t": a.sim_now(),
                "f": {"x0": b"\0" * 8, "u0": b"\0" * 8}}
        n = 0
        for field in ("r", "s", "d", "n"):
            for depth in (900, 1000, 1020):
                payload = b"\x87" + b"".join(msgpack.packb(k) + (_nested(depth) if k == field else msgpack.packb(v))
                                             for k, v in base.items())
                assert 900 < len(payload) <= 4096
                for _ in range(10):
                    a.put(keys.data_key(run, "leader", "f1"), payload)
                    n += 1
        return n

    probe(tmp_path, attack, lambda out, metrics, n: assert_only(metrics, "leader->f1", {"type": n}), reference,
          "deep nesting")


def test_oversize_payloads(tmp_path: Path, reference: dict[str, float]) -> None:
    """5 KB (copied, then refused by size) and 1 MB / 8 MB payloads (refused by their length, never copied)."""
    def attack(a: Attacker, run: str) -> int:
        sizes = [5000] * 20 + [1_000_000] * 5 + [8_000_000] * 2
        for size in sizes:
            a.put(keys.data_key(run, "leader", "f1"), b"\x00" * size)
        return len(sizes)

    probe(tmp_path, attack, lambda out, metrics, n: assert_only(metrics, "leader->f1", {"oversize": n}), reference,
          "oversize")


FLOODER = r"""
import json, os, sys, time
import zenoh
endpoints, key = json.loads(sys.argv[1]), sys.argv[2]
config = zenoh.Config()
for k, v in (("connect/endpoints", json.dumps(endpoints)), ("listen/endpoints", "[]"),
             ("scouting/multicast/enabled", "false")):
    config.insert_json5(k, v)
session = zenoh.open(config)
publisher = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
deadline = time.monotonic() + 60.0  # until f1's subscription is known here (a loaded machine routes late)
while not publisher.matching_status and time.monotonic() < deadline:
    time.sleep(0.05)
print("matched" if publisher.matching_status else "unmatched", flush=True)
payloads = [bytes.fromhex(p) for p in sys.stdin.readline().split()]  # loaded before the attack
print("loaded", flush=True)
sys.stdin.readline()  # "go": the run has reached the attack
started = time.monotonic()
for payload in payloads:  # bounded: the loop ends by itself
    publisher.put(payload)
print(time.monotonic() - started)
time.sleep(2.0)  # what is still queued would be dropped by close
session.close()
"""


def test_a_flood_of_20000_messages(tmp_path: Path, reference: dict[str, float]) -> None:
    """20 000 forged leader messages to f1, as fast as a separate attacker process can put them.

    Each is refused ('future') or, when f1 falls behind, dropped unread from its bounded queue ('overflowed');
    f1 keeps ticking to the end. Counts are asserted, tracking is printed: on this 2-core machine the flood's CPU
    (zenoh's receive threads and the Python callback, ~20 us a message at f1, plus the attacker's own puts) makes
    every agent miss ticks for about a second, the adaptive gains jump, and the tail error rose 2-4x in measured
    runs (a flood on a key nobody subscribes to, pure attacker CPU, already 2.6x). No check inside an agent can
    give back CPU time; Zenoh's TLS and access control (secure mode) keep the attacker from connecting at all.
    The attacker starts with the run, takes the payloads on its stdin before the attack and floods at t = 23 s:
    started at the attack and at nice 19 (as it was), on a busy machine it got no CPU before the run had ended,
    and none of its messages was counted; with the payloads made at the attack, on two busy test workers, the
    20 000 messages did not all leave before the run ended (2026-12-24)."""
    flood = 20_000
    out = tmp_path / "run"
    live = LiveRun(out).start()
    flooder = None
    try:
        endpoints = live.endpoints()
        with Attacker(list(endpoints.values())) as a:
            run = a.data_run()
            # started now, so that its start-up (imports, session, f1's subscription routed to it) is over when
            # the run reaches the attack; the payloads follow on its stdin
            flooder = subprocess.Popen([sys.executable, "-c", FLOODER, json.dumps([endpoints["f1"]]),
                                        keys.data_key(run, "leader", "f1")], stdin=subprocess.PIPE,
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            assert flooder.stdout is not None and flooder.stdout.readline().strip() == "matched"
            # made and handed over before the attack (stamps 100 s ahead of it): at the attack only the puts remain,
            # which a loaded machine can still spread over the rest of the run
            payloads = [leader_payload(run, 10**9 + k, ATTACK_AT + 100.0 + k, x0=50.0).hex() for k in range(flood)]
            assert flooder.stdin is not None
            flooder.stdin.write(" ".join(payloads) + "\n")
            flooder.stdin.flush()
            assert flooder.stdout.readline().strip() == "loaded"
            start = a.wait_sim(ATTACK_AT - 1.0)
            stdout, stderr = flooder.communicate("go\n", timeout=120)
            assert flooder.returncode == 0, stderr
            took = float(stdout.split()[-1])
            ended = a.sim_now()  # on a loaded machine the attacker may still be putting when the run ends
            window = (start, min(ended, DURATION) + 3.0)
        metrics = live.wait()
    finally:
        live.kill()
        if flooder is not None and flooder.poll() is None:
            flooder.kill()
            flooder.communicate()
    f1 = metrics["network"]["agents"]["f1"]
    refused, dropped = f1["rejected"].get("future", 0), f1["overflowed"]
    assert set(f1["rejected"]) <= {"future"}  # refused for its stamps, or dropped unread: a starved f1 may refuse none
    # no more is accounted for than was sent (what else was dropped are genuine messages that waited with them);
    # not every forged message need arrive: zenoh drops samples in transit under congestion (a loaded machine)
    genuine = sum(link["sent"] for name, link in metrics["network"]["links"].items() if name.endswith("->f1"))
    assert 0 < refused + dropped <= flood + genuine
    assert metrics["security"]["under_attack"] and set(metrics["security"]["by_link"]) == {"leader->f1"}
    assert_no_forged_value_used(out, metrics, "f1")
    assert_completed(out, metrics, after=window[0])  # f1 kept on ticking through the flood, to the end
    got = tail(metrics)
    ratio = {f: round(got[f] / reference[f], 2) for f in FOLLOWERS}
    late = disturbed(out, window)
    missed = {a: s["missed_ticks"] for a, s in metrics["network"]["agents"].items()}
    print(f"flood: {flood} puts in {took:.2f} s, over at t = {ended:.1f} s of {DURATION:g}; f1 refused {refused}, "
          f"dropped {dropped} unread; missed ticks {missed}; tail errors {got}, x reference {ratio}; late ticks "
          f"outside the flood {late or 'none'}")
