"""What must happen under partitions and crashes, on the paper's first-order scenario (virtual time, 100 Hz)."""

from __future__ import annotations

import numpy as np
import pytest

from lftrack.agents.testing import RunResult, run, window_error
from lftrack.scenarios import Scenario
from lftrack.transport.faults import Crash, FaultModel, Partition

pytestmark = pytest.mark.timeout(120)


def ticks(result: RunResult, agent: str) -> list[dict]:
    return [r for r in result.records[agent] if r["k"] == "tick"]


def events(result: RunResult, what: str) -> list[tuple[str, float, str | None]]:
    return [(e["agent"], round(e["t"], 6), e.get("peer")) for e in result.events(what)]


def test_partition_of_the_leaders_only_neighbour(paper: Scenario, clean_run: RunResult) -> None:
    """leader <-> f1 cut for [20, 30): everyone runs on the last estimates, and tracking recovers.

    Recovery bound: from 10 s after the heal on, every follower's error envelope is within 1.5x that of the
    fault-free run over the same window (measured 1.3x over [40, 50)).
    """
    cut = Partition(20.0, 30.0, links=(("leader", "f1"),))
    result = run(paper, faults=FaultModel(partitions=(cut,)), duration=50.0)
    x = result.timeseries["x"]
    assert np.all(np.isfinite(x)) and np.abs(x).max() < 10.0  # x0 itself spans [0, 3.2]
    assert result.faults is not None and result.faults.partitioned == 1000  # 10 s of 100 Hz messages to f1
    assert result.stats("f1")["received"]["leader"] == 5001 - 1000
    f1 = {round(r["t"], 6): r["age"].get("leader") for r in ticks(result, "f1")}
    assert f1[29.99] == pytest.approx(10.0, abs=0.011) and f1[30.01] == pytest.approx(0.01, abs=1e-9)
    assert events(result, "partition_start") == [("leader", 20.0, None), ("f1", 20.0, None)]
    assert [e["peers"] for e in result.events("partition_end")] == [["f1"], ["leader"]]
    windows = [e for e in result.fault_events if e["kind"].startswith("partition_")]
    assert windows == [{"t": 20.0, "kind": "partition_start", "window": [20.0, 30.0]},
                       {"t": 30.0, "kind": "partition_end", "window": [20.0, 30.0]}]
    assert window_error(result, 20, 30).max() > 2 * window_error(clean_run, 20, 30).max()  # it did hurt
    assert np.all(window_error(result, 40, 50) < 1.5 * window_error(clean_run, 40, 50).max())


def test_a_follower_that_restarts_fresh_reconverges(paper: Scenario, clean_run: RunResult) -> None:
    """f3 down for [20, 25), back with zeroed observers and d_3 = 0: it re-converges, slowly.

    The adaptive gain has to grow back before the input observer follows u0 again, so the error shrinks
    window after window and is within 1.5x the fault-free level 30 s after the restart (measured 1.14x).
    """
    result = run(paper, faults=FaultModel(crashes=(Crash("f3", 20.0, restart=25.0, resume=False),)))
    assert events(result, "crash") == [("f3", 20.0, None)] and events(result, "restart") == [("f3", 25.0, None)]
    assert [e for e in result.fault_events if "agent" in e] == [
        {"t": 20.0, "agent": "f3", "kind": "crash"}, {"t": 25.0, "agent": "f3", "kind": "restart", "resume": False}]
    lost, back = events(result, "peer_lost"), events(result, "peer_back")
    assert {a for a, t, peer in lost if peer == "f3" and t == 20.0} == {"leader", "f1", "f2", "f4", "f5"}
    assert {a for a, t, peer in back if peer == "f3" and t == 25.0} == {"leader", "f1", "f2", "f4", "f5"}
    f3 = ticks(result, "f3")
    assert len(f3) == 6001 - 500 and not any(20.0 <= r["t"] < 25.0 for r in f3)
    first = next(r for r in f3 if r["t"] >= 25.0)
    assert first["v"]["d"] == [0.0] and first["age"] == {}  # fresh: d = d0, empty mailbox
    t, x = result.timeseries["t"], result.timeseries["x"]
    down, up = (t > 20.1) & (t < 24.9), (t < 20.0) | (t > 25.1)
    assert np.all(np.isnan(x[down, 2])) and np.all(np.isfinite(x[up]))  # the outage is a gap, not a line
    err = [window_error(result, a, a + 10)[2] for a in (30, 40, 50)]
    assert err[0] > err[1] > err[2]
    assert window_error(result, 55, 60)[2] < 1.5 * window_error(clean_run, 55, 60)[2]


def test_a_follower_that_resumes_keeps_its_state(paper: Scenario) -> None:
    result = run(paper, faults=FaultModel(crashes=(Crash("f3", 10.0, restart=12.0, resume=True),)), duration=15.0)
    f3 = ticks(result, "f3")
    before = next(r for r in reversed(f3) if r["t"] < 10.0)
    after = next(r for r in f3 if r["t"] >= 12.0)
    # the plant held still while down (u = 0), the adaptive gain kept its value: only one tick of change
    assert after["v"]["x"] == pytest.approx(before["v"]["x"], abs=0.05)
    assert after["v"]["d"] == pytest.approx(before["v"]["d"], abs=0.05) and after["v"]["d"][0] > 0.1


def test_a_crashed_leader_is_reported_and_followers_keep_running(paper: Scenario) -> None:
    result = run(paper, faults=FaultModel(crashes=(Crash("leader", 20.0),)), duration=30.0)
    assert {a for a, t, peer in events(result, "peer_lost") if peer == "leader" and t == 20.0} == set(
        paper.graph.ids)
    assert max(r["t"] for r in ticks(result, "leader")) < 20.0
    for f in paper.graph.ids:
        assert len(ticks(result, f)) == 3001  # every follower ran to the end
    x = result.timeseries["x"]
    assert np.all(np.isfinite(x)) and np.abs(x).max() < 20.0
    f1_last = ticks(result, "f1")[-1]
    assert f1_last["age"]["leader"] == pytest.approx(10.0, abs=0.02)  # f1 works on the leader's last value


def test_a_restarted_leader_carries_on_where_it_stopped(paper: Scenario) -> None:
    result = run(paper, faults=FaultModel(crashes=(Crash("leader", 5.0, restart=6.0),)), duration=8.0)
    leader = ticks(result, "leader")
    before = next(r for r in reversed(leader) if r["t"] < 5.0)
    after = next(r for r in leader if r["t"] >= 6.0)
    assert after["t"] == 6.0 and after["v"]["x0"] == pytest.approx(before["v"]["x0"], abs=0.02)
    assert {a for a, t, peer in events(result, "peer_back") if peer == "leader" and t == 6.0} == set(paper.graph.ids)
    f1 = {round(r["t"], 6): r["age"]["leader"] for r in ticks(result, "f1") if "leader" in r["age"]}
    assert f1[5.99] == pytest.approx(1.0, abs=0.011) and f1[6.01] == pytest.approx(0.01, abs=1e-9)
