"""Fault decisions per link: seeded and reproducible, at the requested rates, counted and reported."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lftrack.agents.runtime.virtual import VirtualScheduler
from lftrack.transport.faults import (
    DELIVERY_LEAD,
    Bernoulli,
    Constant,
    FaultInjector,
    FaultModel,
    FaultyTransport,
    GilbertElliott,
    LinkFaults,
    LinkRule,
    LogNormal,
    Normal,
    Partition,
    Uniform,
)
from lftrack.transport.keys import alive_key, alive_pattern, data_key, inbox_key
from lftrack.transport.memory import MemoryBus

AGENTS = ("leader", "f1", "f2", "f3")


def injector(model: FaultModel, seed: int = 0, t: float = 0.0, events: list[dict[str, Any]] | None = None
             ) -> FaultInjector:
    return FaultInjector(model, seed=seed, clock=lambda: t, events=None if events is None else events.append)


def within_binomial(k: int, n: int, p: float, z: float = 4.5) -> bool:
    """``k`` successes in ``n`` trials is within ``z`` standard deviations of ``n p``."""
    return abs(k - n * p) <= z * math.sqrt(n * p * (1 - p))


laws = st.one_of(
    st.builds(Constant, st.floats(0, 1)),
    st.builds(lambda a, w: Uniform(a, a + w), st.floats(0, 1), st.floats(0, 1)),
    st.builds(Normal, st.floats(-1, 1), st.floats(0, 1)),
    st.builds(LogNormal, st.floats(1e-3, 1), st.floats(0, 2)),
)
losses = st.one_of(st.builds(Bernoulli, st.floats(0, 1)),
                   st.builds(GilbertElliott, st.floats(0, 1), st.floats(0, 1), st.floats(0, 1), st.floats(0, 1)))
faults = st.builds(LinkFaults, laws, st.floats(0, 0.5), losses, st.floats(0, 1))
traffic = st.lists(st.tuples(st.sampled_from(AGENTS), st.sampled_from(AGENTS)).filter(lambda link: link[0] != link[1]),
                   min_size=1, max_size=300)


@settings(max_examples=60, deadline=None)
@given(link_faults=faults, seed=st.integers(0, 2**63), sends=traffic)
def test_fault_draws_are_a_function_of_seed_and_link_only(link_faults: LinkFaults, seed: int,
                                                          sends: list[tuple[str, str]]) -> None:
    """Same seed → same decisions; and a link's decisions do not depend on the traffic on other links."""
    model = FaultModel(default=link_faults)
    a, b = injector(model, seed), injector(model, seed)
    mixed = [(link, a.plan(*link)) for link in sends]
    assert mixed == [(link, b.plan(*link)) for link in sends]
    for link in set(sends):
        alone = injector(model, seed)
        assert [alone.plan(*link) for _ in range(sends.count(link))] == [p for s, p in mixed if s == link]
    assert all(d >= 0 for _, plan in mixed for d in plan)


def test_different_seeds_give_different_draws() -> None:
    model = FaultModel(default=LinkFaults(delay=Uniform(0.0, 0.1), loss=Bernoulli(0.3)))
    plans = [[injector(model, seed).plan("f1", "f2") for _ in range(50)] for seed in (0, 1)]
    assert plans[0] != plans[1]


def test_bernoulli_loss_rate_within_binomial_bound() -> None:
    inj, n, p = injector(FaultModel(default=LinkFaults(loss=Bernoulli(0.1)))), 20_000, 0.1
    lost = sum(not inj.plan("f1", "f2") for _ in range(n))
    assert within_binomial(lost, n, p)
    assert inj.statistics().lost == lost and inj.statistics().offered == n


def test_gilbert_elliott_bursts() -> None:
    """Long-run rate as the chain's stationary law says; losses come in bursts of mean length 1 / p_bg."""
    ge, n = GilbertElliott(p_gb=0.02, p_bg=0.25, loss_good=0.0, loss_bad=1.0), 40_000
    inj = injector(FaultModel(default=LinkFaults(loss=ge)))
    lost = np.array([not inj.plan("f1", "f2") for _ in range(n)])
    rho = 1 - ge.p_gb - ge.p_bg  # lag-1 correlation of the chain: inflates the variance of the mean
    sd = math.sqrt(ge.mean_loss * (1 - ge.mean_loss) / n * (1 + rho) / (1 - rho))
    assert abs(lost.mean() - ge.mean_loss) < 4.5 * sd
    starts = np.flatnonzero(np.diff(lost.astype(int)) == 1)
    assert abs(lost.sum() / len(starts) - 1 / ge.p_bg) < 0.5  # mean burst length ≈ 4 messages


def test_delay_laws_and_jitter() -> None:
    n = 5000
    for law, mean in [(Constant(0.05), 0.05), (Uniform(0.01, 0.03), 0.02), (Normal(0.05, 0.01), 0.05),
                      (LogNormal(0.02, 0.5), 0.02 * math.exp(0.125))]:
        inj = injector(FaultModel(default=LinkFaults(delay=law, jitter=0.005)))
        delays = np.array([inj.plan("f1", "f2")[0] for _ in range(n)])
        assert delays.min() >= 0 and abs(delays.mean() - mean) < 0.002, law
    clipped = injector(FaultModel(default=LinkFaults(delay=Normal(0.0, 0.01))))
    assert min(clipped.plan("f1", "f2")[0] for _ in range(100)) == 0.0


def test_duplicates_and_reordering_are_counted_and_reported() -> None:
    events: list[dict[str, Any]] = []
    inj = injector(FaultModel(default=LinkFaults(delay=Uniform(0.0, 0.1), duplicate=0.2)), events=events)
    n = 5000
    copies = sum(len(inj.plan("f1", "f2")) for _ in range(n))
    stats = inj.statistics()
    assert within_binomial(stats.duplicated, n, 0.2) and copies == n + stats.duplicated == stats.forwarded
    assert stats.reordered > 0  # all sent at t = 0 with random delays: later copies often arrive first
    kinds = {e["kind"] for e in events}
    assert kinds == {"duplicated", "reordered"} and all(e["link"] == "f1->f2" and e["t"] == 0.0 for e in events)
    assert inj.link_statistics()["f1->f2"]["duplicated"] == stats.duplicated


def test_partition_windows_use_the_clock() -> None:
    now = [0.0]
    model = FaultModel(partitions=(Partition(1.0, 2.0, links=(("leader", "f1"),)),))
    inj = FaultInjector(model, seed=0, clock=lambda: now[0])
    outcome = {}
    for t in (0.5, 1.0, 1.5, 2.0):
        now[0] = t
        outcome[t] = (inj.plan("leader", "f1"), inj.plan("f1", "leader"), inj.plan("f1", "f2"))
    assert outcome[0.5] == outcome[2.0] == ([0.0], [0.0], [0.0])
    assert outcome[1.0] == outcome[1.5] == ([], [], [0.0])  # [start, end): cut at start, open at end
    assert inj.statistics().partitioned == 4


def test_faulty_transport_delays_on_the_scheduler_and_passes_non_data_keys() -> None:
    sched = VirtualScheduler()
    bus = MemoryBus(sched)
    model = FaultModel(default=LinkFaults(delay=Constant(0.25)),
                       links=(LinkRule("f2", "f1", loss=Bernoulli(1.0)),),
                       partitions=(Partition(0.0, 100.0, links=(("*", "*"),)),))
    clean_model = FaultModel(default=LinkFaults(delay=Constant(0.25)), links=model.links)
    sender = FaultyTransport(bus.connect("f2"), clean_model, sched, sched.now, seed=3, time_scale=2.0)
    cut = FaultyTransport(bus.connect("leader"), model, sched, sched.now, seed=3)
    receiver = bus.connect("f1")
    got: list[tuple[float, str]] = []
    tokens: list[tuple[str, bool]] = []
    receiver.subscribe(inbox_key("r", "f1"), lambda key, payload: got.append((sched.now(), key)))
    receiver.subscribe("lftrack/r/control/**", lambda key, payload: got.append((sched.now(), key)))
    receiver.watch_tokens(alive_pattern("r"), lambda key, alive: tokens.append((key, alive)))
    sender.publish(data_key("r", "f3", "f1"), b"late")  # the f3->f1 link: 0.25 simulated s = 0.5 scheduler s
    sender.publish(data_key("r", "f2", "f1"), b"lost")
    cut.publish(data_key("r", "leader", "f1"), b"partitioned")
    cut.publish("lftrack/r/control/start", b"control")  # not a data key: untouched by loss and partitions
    cut.declare_token(alive_key("r", "leader"))
    sched.run_until(10.0)
    # handed on DELIVERY_LEAD (simulated) before t_s + D: at the time scale 2, 2 ms of scheduler time early
    late = (pytest.approx(0.5 - 2 * DELIVERY_LEAD), data_key("r", "f3", "f1"))
    assert got == [(0.0, "lftrack/r/control/start"), late]
    assert tokens == [(alive_key("r", "leader"), True)]
    assert sender.fault_statistics().lost == 1 and cut.fault_statistics().partitioned == 1
    # statistics() counts what was offered (the Transport contract); the inner transport saw what got through
    assert sender.statistics().published == 2 and sender.inner.statistics().published == 1


def test_messages_in_flight_from_a_closed_sender_are_dropped_and_counted() -> None:
    sched = VirtualScheduler()
    bus = MemoryBus(sched)
    sender = FaultyTransport(bus.connect("f1"), FaultModel(default=LinkFaults(delay=Constant(1.0))), sched,
                             sched.now, seed=0)
    sender.publish(data_key("r", "f1", "f2"), b"x")
    sender.close()
    sched.run_until(2.0)
    assert sender.fault_statistics().closed == 1 and sender.fault_statistics().forwarded == 0
