"""Faults in the real network path: agents in their own namespaces, real Zenoh over TCP, iptables/NFQUEUE faults.

``paper-first-order`` at 100 Hz (pinned by the conftest), 2x faster than real time (200 ticks per wall second
per agent; at 4x a 2-core machine shared with other test runs starves the agents). Times in
the telemetry are simulated seconds; the network works in wall seconds (the lease is 2 s wall), so the checks
convert with the run's speed. Ages are "age at use": at each tick, how old (by the sender's stamp) the value
the receiver used from each sender was. A clean link shows ~2-3 ms wall (half a tick period plus delivery).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lftrack.agents.analysis.timeseries_io import load_npz
from lftrack.agents.runtime.telemetry import read_records
from lftrack.agents.testing.netns import NetnsLab
from lftrack.agents.testing.soundness import assert_sound
from lftrack.scenarios import Scenario

pytestmark = [pytest.mark.netns, pytest.mark.slow, pytest.mark.timeout(150)]

Lab = Callable[[Sequence[str]], NetnsLab]
SPEED = 2.0  # 100 Hz simulated = 200 ticks per wall second per agent: holds on a busy 2-core machine
LEASE_S = 2.0  # lftrack.transport.zenoh_link.TUNED_CONFIG: transport/link/tx/lease
NO_GOSSIP = ["scouting/gossip/enabled:false"]  # no gossip autoconnect: each pair dials one way (launch.mesh)
SPLIT = ("zenoh left a split session after the heal (known: eclipse-zenoh/zenoh#2806, mutual dialing + one-sided "
         "lease expiry merges the reconnect into the stale transport, declarations are never re-sent); here gossip "
         f"autoconnect makes every pair dial both ways; with {NO_GOSSIP} no such split was seen")
CLEAN = [("f1", "f2"), ("f2", "f1"), ("f1", "f5"), ("f5", "f1"), ("f3", "f4"), ("f4", "f5")]  # no fault on them


def _ticks(out: Path, agent: str) -> list[dict[str, Any]]:
    return [r for r in read_records(out / "agents" / f"{agent}.telemetry") if r["k"] == "tick"]


def _age_ms(out: Path, src: str, dst: str, start: float, end: float, speed: float) -> np.ndarray:
    """Wall ms: age at use of ``src``'s value at ``dst``'s ticks in ``[start, end)`` (simulated s)."""
    ages = [r["age"][src] for r in _ticks(out, dst) if start <= r["t"] < end and src in r["age"]]
    return np.array(ages) / speed * 1e3


def _newest_stamp(out: Path, src: str, dst: str, start: float, end: float) -> float:
    """The newest sender stamp of ``src``'s values that ``dst`` used in ``[start, end)``."""
    return max(r["t"] - r["age"][src] for r in _ticks(out, dst) if start <= r["t"] < end and src in r["age"])


def _first(metrics: dict[str, Any], what: str, after: float, **match: str) -> dict[str, Any] | None:
    """The first lab event ``what`` at or after simulated time ``after`` whose fields match."""
    return next((e for e in metrics["netns"]["events"] if e["what"] == what and e["t"] is not None
                 and e["t"] >= after and all(e.get(k) == v for k, v in match.items())), None)


def _link_event(metrics: dict[str, Any], what: str, after: float, a: str, b: str) -> dict[str, Any] | None:
    """The first ``tcp up``/``tcp down`` between ``a`` and ``b`` (seen from either end) after ``after``."""
    found = [e for e in (_first(metrics, what, after, agent=a, peer=b), _first(metrics, what, after, agent=b, peer=a))
             if e is not None]
    return min(found, key=lambda e: e["t"]) if found else None


def _assert_kept_running(out: Path, followers: Sequence[str], start: float, end: float, *,
                         bound: float = 100.0) -> None:
    """Every follower ticked through ``[start, end)`` with finite states of modest size."""
    for f in followers:
        window = [r for r in _ticks(out, f) if start <= r["t"] < end]
        assert len(window) > 0.8 * (end - start) * 100, (f, len(window))
        assert all(math.isfinite(v) and abs(v) < bound for r in window for v in r["v"]["x"]), f


def _fault(metrics: dict[str, Any], what: str) -> tuple[float, float]:
    """``(start, in place)`` in simulated s of the first fault event ``what`` (its rules take ``applied_s``)."""
    e = _first(metrics, what, -math.inf)
    assert e is not None, f"no {what!r} event in the lab's record"
    return e["t"], e["t"] + e["applied_s"] * metrics["launcher"]["speed"]


def _wall(event: dict[str, Any] | float | None, since: float, speed: float) -> float | None:
    """Wall seconds from simulated time ``since`` to an event (or a time), rounded; None if it never came."""
    t = event["t"] if isinstance(event, dict) else event
    return None if t is None else round((t - since) / speed, 2)


def _heard_again(out: Path, src: str, dst: str, after: float, speed: float, fresh_ms: float = 50.0) -> float | None:
    """The first tick of ``dst`` at or after ``after`` that used a value of ``src`` younger than ``fresh_ms`` wall."""
    return next((r["t"] for r in _ticks(out, dst) if r["t"] >= after and src in r["age"]
                 and r["age"][src] / speed * 1e3 < fresh_ms), None)


def _error(out: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(t, max_i |x_i - x0|)`` on the run's grid (NaN where a follower has no data, e.g. past its last tick)."""
    ts, _ = load_npz(out / "timeseries.npz")
    return ts["t"], np.abs(ts["x"] - ts["x0"][:, None, :]).max(axis=(1, 2))


def _assert_sound(metrics: dict[str, Any], out: Path) -> None:
    """The run itself was sound: every agent ran to the end, every tick slot was ticked or counted missed, and
    the run equals its own replay (:mod:`lftrack.agents.testing.soundness`; faults here cut links, so delivery
    is not asked for)."""
    for agent, stats in metrics["network"]["agents"].items():
        early = [e for e in stats["events"] if e["what"] == "stopped early"]
        assert not early, (f"{agent} stopped early at t = {early[0]['t']:.1f} s: it lost the coordinator's session "
                           "(a starved process misses the 2 s lease: is the machine overloaded?)")
    assert_sound(out, min_delivery=0.0)


def _assert_clean_links(out: Path, start: float, end: float, speed: float, *, spare: str = "",
                        max_ms: float = 500.0) -> None:
    for src, dst in CLEAN:
        if spare in (src, dst):
            continue
        age = _age_ms(out, src, dst, start, end, speed)
        assert age.size > 0.8 * (end - start) * 100, (src, dst, age.size)
        assert np.percentile(age, 95) < 50.0 and age.max() < max_ms, (f"{src}->{dst} stalled: p95 "
                                                                       f"{np.percentile(age, 95):.1f} ms, "
                                                                       f"max {age.max():.0f} ms")


def test_random_packet_drop_on_the_leader_link_makes_its_data_old(
        netns_lab: Lab, paper_first_order: Scenario, tmp_path: Path) -> None:
    """30 % of the IP packets on leader <-> f1 dropped (both ways, so data and ACKs), for the whole run.

    TCP hides the drop: it retransmits, so no message is lost *in the network*, but every lost segment (or
    ACK) waits for a retransmission timeout (>= 200 ms, doubling when the retransmission is lost too) and the
    stream stalls behind it. Zenoh sends estimates with ``CongestionControl.DROP``: while the socket is
    stalled, new estimates are discarded at the sender instead of queued. Measured over 8 runs: the leader's
    value at f1 is p50 0.2-2.1 s and p95 0.8-7.4 s wall old (clean links: ~2.5-5 ms); received/sent on the
    link 0.06-0.95 (typically ~0.5); a stall longer than the 2 s lease sometimes closes the session, which
    reconnects within ~1 s. So the network tracks a stale leader and the error does not settle (up to 6-11
    at the end, against ~0.5 without the drop), but every agent keeps running and the other links are clean.
    So received/sent is *not* ~1 (the issue's guess): the loss moves from the wire to zenoh's send queue.
    """
    sc = paper_first_order
    lab = netns_lab(sc.agent_ids)
    out = tmp_path / "run"
    duration = 30.0
    metrics = lab.run(sc, out, duration=duration, speed=SPEED, schedule=[(0.0, lambda: lab.drop("leader", "f1", 0.3))])
    _assert_sound(metrics, out)
    link = metrics["network"]["links"]["leader->f1"]
    age = _age_ms(out, "leader", "f1", 2.0, duration, SPEED)
    p50, p95 = np.percentile(age, 50), np.percentile(age, 95)
    print(f"leader->f1 under 30% drop: received {link['received']}/{link['sent']}, age p50 {p50:.0f} ms, "
          f"p95 {p95:.0f} ms, max {age.max():.0f} ms wall")
    assert 0 < link["received"] <= link["sent"], link
    assert p50 > 50.0, f"the drop should show as delay: p50 age {p50:.1f} ms"
    assert metrics["network"]["agents"]["f1"]["rejected"] == {}
    _assert_clean_links(out, 2.0, duration, SPEED)
    _assert_kept_running(out, sc.graph.ids, 0.0, duration)


def test_cut_of_the_leader_link_is_detected_within_the_lease_and_tracking_recovers(
        netns_lab: Lab, paper_first_order: Scenario, tmp_path: Path) -> None:
    """leader <-> f1 DROP from t = 20 to 28 s (4 s wall at 2x): f1 is the only follower that hears the leader.

    During the cut every follower keeps running on what it has (f1 on the leader's last x0, u0), so the
    error grows (measured peak 3.2-3.3) but stays finite. Zenoh notices the silent link when the lease
    expires (measured 1.6-2.6 s wall after the cut, when it closes the TCP connection); after the heal the
    dialing side opens a new connection within its retry period (measured 0.65-1.3 s wall), but data flows
    again only once both ends have dropped the old session: measured 0.7-5.6 s wall after the heal (the
    bound is 8 s). Tracking then recovers: over the run's last 5 simulated s the error is below half its peak
    while f1 was cut off, and below 1.2 (quiet machine: <= 0.4 from 8 simulated s after the data is back; a clean
    run shows 0.2-1.0 there). How fast it recovers is not asserted: it depends on how long f1 was cut off, which
    the reconnect's wall time decides (a CI run at high load heard the leader again 3.0 s wall after the heal,
    and its error was still 1.92 8 simulated s later, 0.47 at the end).
    """
    speed, cut, heal, duration = SPEED, 20.0, 28.0, 60.0
    sc = paper_first_order
    lab = netns_lab(sc.agent_ids)
    out = tmp_path / "run"
    metrics = lab.run(sc, out, duration=duration, speed=speed,
                      schedule=[(cut, lambda: lab.cut("leader", "f1")), (heal, lambda: lab.heal("leader", "f1"))])
    _assert_sound(metrics, out)
    t_cut, t_cut_in = _fault(metrics, "cut")
    t_heal, _ = _fault(metrics, "heal")
    down = _link_event(metrics, "tcp down", t_cut, "leader", "f1")
    up = _link_event(metrics, "tcp up", t_heal, "leader", "f1")
    again = _heard_again(out, "leader", "f1", t_heal, speed)
    t, err = _error(out)
    finite = np.isfinite(err)  # NaN: a gap in a follower's telemetry
    during = err[(t >= t_cut) & (t < (again or duration)) & finite]  # f1 without the leader
    recovered = 8.0  # simulated s after f1 hears the leader again: printed
    soon = err[(t >= (again or duration) + recovered) & finite]
    end = err[(t >= duration - 5.0) & finite]
    print(f"cut: link closed {_wall(down, t_cut, speed)} s wall after the cut; after the heal a connection after "
          f"{_wall(up, t_heal, speed)} s, data after {_wall(again, t_heal, speed)} s; error peak while cut off "
          f"{during.max():.2f}, max from {recovered:g} s after the data is back {soon.max() if soon.size else None}, "
          f"in the last 5 s {end.max() if end.size else None}")
    assert down is not None and down["t"] < t_heal, "zenoh kept the cut link open until the heal"
    assert 0.5 * LEASE_S <= (down["t"] - t_cut) / speed <= 2.0 * LEASE_S
    assert _newest_stamp(out, "leader", "f1", t_cut, t_heal) <= t_cut_in + 0.02, "the cut let something through"
    _assert_kept_running(out, sc.graph.ids, t_cut, t_heal, bound=20.0)  # on their estimates
    assert not [e for e in metrics["launcher"]["events"] if e["what"] == "lost" and (e["t"] or 0.0) < duration]
    _assert_clean_links(out, t_cut, t_heal, speed)
    if again is None:
        pytest.xfail(SPLIT)
    assert (again - t_heal) / speed < 8.0, "f1 did not hear the leader again within 8 s"
    assert np.percentile(_age_ms(out, "leader", "f1", again + 1.0, duration, speed), 95) < 50.0
    assert end.size > 0 and end.max() < min(1.2, 0.5 * during.max()), "tracking did not recover"


@pytest.mark.parametrize("cfg", [pytest.param([], id="default"), pytest.param(NO_GOSSIP, id="no-gossip")])
def test_an_isolated_follower_does_not_stall_the_healthy_ones(
        netns_lab: Lab, paper_first_order: Scenario, tmp_path: Path, cfg: list[str]) -> None:
    """f3 cut off from every other agent (DROP, its TCP connections go silent) from t = 10 to 18 s (4 s wall).

    A dead peer must not stall the others: their sends to f3 go into silent sockets until the lease expires.
    Between the healthy agents (every link not touching f3) the values keep arriving fresh throughout the
    window, also around the lease expiry: p95 age < 50 ms, max < 0.5 s wall (a stall would show as an age of
    seconds, up to the lease; measured worst 7-41 ms, 63-103 ms on a machine loaded by other test runs).
    f3's neighbours stop hearing it; zenoh closes their links to it after 1.6-2.6 s wall.

    After the rejoin f2 and f4 hear f3 again within 0.3-3.8 s wall, except that with zenoh's default gossip
    (every pair then dials both ways) one of the two links stayed dead to the end in 4 of 9 runs: a TCP
    connection is up, but no data flows (see ``SPLIT``): an expected failure. Without gossip (``no-gossip``,
    each pair dials one way as ``launch.mesh`` says) it recovered in 7 of 7 runs (0.3-3.3 s): asserted.
    """
    iso, rejoin, duration = 10.0, 18.0, 40.0
    sc = paper_first_order
    lab = netns_lab(sc.agent_ids)
    out = tmp_path / "run"
    metrics = lab.run(sc, out, duration=duration, speed=SPEED, cfg=cfg,
                      schedule=[(iso, lambda: lab.isolate("f3")), (rejoin, lambda: lab.rejoin("f3"))])
    _assert_sound(metrics, out)
    (t_iso, t_iso_in), (t_back, _) = _fault(metrics, "isolate"), _fault(metrics, "rejoin")
    worst = {f"{s}->{d}": round(float(_age_ms(out, s, d, t_iso, t_back, SPEED).max())) for s, d in CLEAN
             if "f3" not in (s, d)}
    downs = {p: _link_event(metrics, "tcp down", t_iso, "f3", p) for p in ("f2", "f4")}
    agains = {p: _heard_again(out, "f3", p, t_back, SPEED) for p in ("f2", "f4")}
    print(f"isolation of f3: worst age on the healthy links {worst} ms wall; links to f3 closed after "
          f"{ {p: _wall(e, t_iso, SPEED) for p, e in downs.items()} } s, f3 heard again "
          f"{ {p: _wall(t, t_back, SPEED) for p, t in agains.items()} } s wall after the rejoin")
    _assert_clean_links(out, t_iso, t_back, SPEED, spare="f3")
    for peer in ("f2", "f4"):
        assert _newest_stamp(out, "f3", peer, t_iso, t_back) <= t_iso_in + 0.02, f"{peer} still heard f3"
        down = downs[peer]
        assert down is not None and down["t"] < t_back, f"zenoh kept {peer}'s link to f3 open"
        assert (down["t"] - t_iso) / SPEED <= 2.0 * LEASE_S, (peer, down)
    _assert_kept_running(out, sc.graph.ids, t_iso, t_back)
    if None in agains.values() and not cfg:
        pytest.xfail(SPLIT)
    for peer, again in agains.items():
        assert again is not None and (again - t_back) / SPEED <= 6.0, f"{peer} did not hear f3 again within 6 s"


def test_nfqueue_delay_adds_its_delay_to_the_message_age(
        netns_lab: Lab, paper_first_order: Scenario, tmp_path: Path) -> None:
    """50 ms on f1 <-> f2 (each packet held 50 ms in an NFQUEUE, both ways) from t = 10 s to the end.

    TCP delivers everything, just later: the p50 age at use of f1's values at f2 (and of f2's at f1) grows
    by the delay (measured +48.7 to +50.3 ms); nothing is lost; the other links do not change (+-0.4 ms).
    """
    delay, start, duration = 0.05, 8.0, 24.0
    sc = paper_first_order
    lab = netns_lab(sc.agent_ids)
    out = tmp_path / "run"
    metrics = lab.run(sc, out, duration=duration, speed=SPEED, schedule=[(start, lambda: lab.delay("f1", "f2", delay))])
    _assert_sound(metrics, out)
    _, t_on = _fault(metrics, "delay")
    settle = 0.5 * SPEED  # half a wall second
    added = {}
    for src, dst in (("f1", "f2"), ("f2", "f1"), ("f1", "f5"), ("leader", "f1")):
        before = np.percentile(_age_ms(out, src, dst, 2.0, start, SPEED), 50)
        during = np.percentile(_age_ms(out, src, dst, t_on + settle, duration, SPEED), 50)
        added[f"{src}->{dst}"] = during - before
    print(f"p50 age added by a {delay * 1e3:g} ms NFQUEUE delay on f1<->f2: "
          + ", ".join(f"{k} {v:+.1f} ms" for k, v in added.items()))
    for link in ("f1->f2", "f2->f1"):
        assert 0.8 * delay * 1e3 < added[link] < 1.3 * delay * 1e3, (link, added)
        counts = metrics["network"]["links"][link]
        assert counts["received"] >= 0.97 * counts["sent"], (link, counts)
    for link in ("f1->f5", "leader->f1"):
        assert abs(added[link]) < 5.0, (link, added)
