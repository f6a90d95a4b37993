"""The batched engine against the agent runner: the same recorded states where nothing is random, the same
distribution over seeds where something is."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from lftrack import scenarios
from lftrack.agents.batch import analyse_runs, simulate_batch, unbatchable
from lftrack.agents.batch._analysis import network_of, series_of
from lftrack.agents.batch._links import _BLOCK
from lftrack.agents.batch.engine import leader_track, ticks_of
from lftrack.agents.runtime.agent import LeaderCore
from lftrack.agents.runtime.results import merge_run, network_statistics
from lftrack.agents.runtime.virtual import simulate_virtual, summarize
from lftrack.scenarios import Scenario
from lftrack.transport.faults import (
    Bernoulli,
    Constant,
    Crash,
    FaultModel,
    GilbertElliott,
    LinkFaults,
    LinkRule,
    Partition,
    Uniform,
)

pytestmark = pytest.mark.timeout(300)
DURATION = 6.0


def _load(name: str, **runtime: object) -> Scenario:
    sc = scenarios.load(name)
    return dataclasses.replace(sc, runtime=dataclasses.replace(sc.runtime, **runtime), faults=FaultModel.none())


def _both(sc: Scenario, model: FaultModel, duration: float = DURATION):
    grid = merge_run(sc, {}, duration)["t"]
    runs = simulate_batch(sc, [model], [0], duration=duration, grid=grid)
    agents = simulate_virtual(sc, seed=0, duration=duration, faults=model, progress=False)
    return runs, agents, grid


CASES = {
    "first order, fault-free": ("paper-first-order", {}, FaultModel()),
    "first order, 20 ms": ("paper-first-order", {}, FaultModel(default=LinkFaults(delay=Constant(0.02)))),
    "first order, every copy twice, 20 ms": (  # the second copy, used at the same tick, is stale
        "paper-first-order", {}, FaultModel(default=LinkFaults(delay=Constant(0.02), duplicate=1.0))),
    "first order, implicit, 50 ms": ("paper-first-order", {"discretization": "implicit"},
                                     FaultModel(default=LinkFaults(delay=Constant(0.05)))),
    "second order, fault-free": ("paper-second-order", {}, FaultModel()),
    "second order, 30 ms, leader link 0.1 s": (
        "paper-second-order", {}, FaultModel(default=LinkFaults(delay=Constant(0.03)),
                                             links=(LinkRule(src="leader", delay=Constant(0.1)),))),
    "simplified, partition + max_age": (
        "simplified-first-order", {"max_age": 0.3},
        FaultModel(default=LinkFaults(delay=Constant(0.01)),
                   partitions=(Partition(1.0, 2.5, links=(("leader", "f1"), ("f2", "f3"))),))),
}


@pytest.mark.parametrize("case", list(CASES))
def test_recorded_states_are_those_of_the_agent_runner(case: str) -> None:
    name, runtime, model = CASES[case]
    sc = _load(name, **runtime)
    runs, agents, grid = _both(sc, model)
    ts_batch, ts_agents = series_of(sc, runs, 0, grid), merge_run(sc, agents.records, DURATION)
    assert sorted(ts_batch) == sorted(ts_agents)
    for key, ref in ts_agents.items():
        assert ts_batch[key].shape == ref.shape, key
        assert np.array_equal(np.isnan(ts_batch[key]), np.isnan(ref)), key
        np.testing.assert_allclose(ts_batch[key], ref, rtol=0, atol=1e-9, equal_nan=True, err_msg=key)
    assert np.ptp(ts_agents["x"][:, :, 0]) > 1.0  # the runs move: an all-zero comparison would pass trivially
    net_agents = network_statistics(agents.records, {a: sc.runtime.rate_of(a) for a in sc.agent_ids},
                                    sc.runtime.speed)
    net_batch = network_of(sc, runs, 0)
    assert net_batch["links"] == net_agents["links"]
    assert net_batch["message_age_s"] == net_agents["message_age_s"]
    for agent, a in net_agents["agents"].items():
        b = net_batch["agents"][agent]
        for key in ("ticks", "received", "stale", "overwritten", "expired", "message_age_s", "on_time_fraction"):
            assert b[key] == a[key], (agent, key)


@pytest.mark.parametrize("name", scenarios.shipped())
def test_the_leader_track_is_what_the_leader_core_sends(name: str) -> None:
    sc = scenarios.load(name)
    t = ticks_of(sc, 20.0)
    core = LeaderCore("batch", sc.leader, (*sc.algorithm.leader_fields, "du0"), {"f1": 1.0},
                      period=1.0 / sc.runtime.rate_of("leader"))
    steps = [dict(core.step(now)) for now in t.tolist()]
    track = leader_track(dataclasses.replace(sc, algorithm=dataclasses.replace(
        sc.algorithm, leader_fields=(*sc.algorithm.leader_fields, "du0"))), t)
    assert np.ptp(track["x0"]) > 0.1
    for q in ("x0", "v0", "u0", "du0"):
        np.testing.assert_array_equal(track[q], np.array([s[q] for s in steps]), err_msg=f"{name} {q}")


def test_the_metrics_are_those_of_the_agent_runner() -> None:
    sc = _load("paper-first-order")
    model = FaultModel(default=LinkFaults(delay=Constant(0.05)))
    rows = analyse_runs(sc, [model], [0], lambda i, analysis, counts: analysis.metrics, duration=8.0)
    agents = simulate_virtual(sc, seed=0, duration=8.0, faults=model, progress=False)
    _, reference = summarize(sc, agents.records, duration=8.0, faults=model)
    for path in (("tracking", "tail_max"), ("deviation_from_ideal", "x", "rms"), ("d", "growth_last_tail")):
        a, b = reference, rows[0]
        for key in path:
            a, b = a[key], b[key]
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-9, err_msg=str(path))
    assert [w["code"] for w in rows[0]["health"]["warnings"]] == [w["code"] for w in reference["health"]["warnings"]]


DIVERGING = {  # k1, faults, max_age, duration
    "fault-free": (80.0, FaultModel(), None, 12.0),
    "10 ms, partition": (80.0, FaultModel(default=LinkFaults(delay=Constant(0.01)), partitions=(
        Partition(11.5, 12.0, links=(("f1", "f2"),)),)), None, 12.0),
    "10 ms, max_age": (80.0, FaultModel(default=LinkFaults(delay=Constant(0.01))), 0.1, 12.0),
    "50 ms: copies in flight": (300.0, FaultModel(default=LinkFaults(delay=Constant(0.05))), None, 4.0),
}


@pytest.mark.parametrize("case", list(DIVERGING))
def test_a_diverging_run_is_marked_diverged_by_both(case: str) -> None:
    # The agents' guard refuses estimates beyond [runtime] plausible, which the batched engine does not model:
    # unbounded here, so that both see the same divergence. The agents stop mid-way through a block of the
    # engine's fault draws: what they would have sent after it is neither delivered nor counted; what they had in
    # flight is dropped (closed); a diverged receiver counts nothing more (stale, overwritten, expired).
    k1, model, max_age, duration = DIVERGING[case]
    base = _load("baseline-first-order", rate_hz=100.0, plausible=math.inf, max_age=max_age)
    sc = dataclasses.replace(base, params=dataclasses.replace(base.params, k1=k1))
    runs, agents, grid = _both(sc, model, duration=duration)
    died = {fid: float(runs.t[k]) for fid, k in zip(sc.graph.ids, runs.died[0], strict=True) if k < runs.t.size}
    events = {a: r["t"] for a, recs in agents.records.items() for r in recs if r.get("what") == "diverged"}
    assert died and died == events
    assert all(k % _BLOCK for k in runs.died[0])  # inside a block
    ts_batch, ts_agents = series_of(sc, runs, 0, grid), merge_run(sc, agents.records, duration)
    for key, ref in ts_agents.items():
        assert np.array_equal(np.isnan(ts_batch[key]), np.isnan(ref)), key
        np.testing.assert_allclose(ts_batch[key], ref, rtol=0, atol=1e-9, equal_nan=True, err_msg=key)
    net_agents = network_statistics(agents.records, {a: sc.runtime.rate_of(a) for a in sc.agent_ids},
                                    sc.runtime.speed)
    net_batch = network_of(sc, runs, 0)
    assert net_batch["links"] == net_agents["links"]
    for agent, a in net_agents["agents"].items():
        for key in ("received", "stale", "overwritten", "expired"):
            assert net_batch["agents"][agent][key] == a[key], (agent, key)
    counted = agents.fault_statistics
    assert {k: int(v[0]) for k, v in runs.faults.items()} == {
        "offered": counted.offered, "lost": counted.lost, "partitioned": counted.partitioned,
        "duplicated": counted.duplicated, "closed": counted.closed}
    assert (counted.closed > 0) == (case == "50 ms: copies in flight")
    if max_age is not None:
        assert sum(a["expired"] for a in net_agents["agents"].values()) > 0


def _metric_over_seeds(sc: Scenario, model: FaultModel, seeds: int, duration: float) -> tuple[np.ndarray, np.ndarray]:
    """Per seed, on each engine: the rms deviation of x from the ideal graph (moves with every lost message)."""
    def metric(m: dict) -> float:
        return m["deviation_from_ideal"]["x"]["rms"]

    batch = analyse_runs(sc, [model] * seeds, list(range(seeds)), lambda i, a, c: metric(a.metrics),
                         duration=duration)
    agents = []
    for seed in range(seeds):
        run = simulate_virtual(sc, seed=seed, duration=duration, faults=model, progress=False)
        agents.append(metric(summarize(sc, run.records, duration=duration, faults=model)[1]))
    return np.array(batch), np.array(agents)


def _same_mean(a: np.ndarray, b: np.ndarray) -> None:
    """Welch's test at 1 %: the engines' means over seeds agree (the seeds draw different numbers in each)."""
    assert np.std(a) > 0 and np.std(b) > 0  # the faults really are random
    result = stats.ttest_ind(a, b, equal_var=False)
    assert result.pvalue > 0.01, (a.mean(), b.mean(), result)
    assert stats.ks_2samp(a, b).pvalue > 0.01


def test_random_loss_and_delay_have_the_distribution_of_the_agent_runner() -> None:
    sc = _load("paper-first-order", rate_hz=100.0)
    model = FaultModel(default=LinkFaults(delay=Uniform(0.0, 0.06), loss=Bernoulli(0.4)))
    batch, agents = _metric_over_seeds(sc, model, seeds=20, duration=5.0)
    _same_mean(batch, agents)


def test_the_counts_of_copies_have_the_distribution_of_the_agent_runner() -> None:
    # Random delays reorder copies and land several on one tick: received, stale and overwritten as the agents count.
    sc = _load("paper-first-order", rate_hz=100.0)
    model = FaultModel(default=LinkFaults(delay=Uniform(0.0, 0.06), loss=Bernoulli(0.2), duplicate=0.2))
    seeds, duration = 10, 3.0
    runs = simulate_batch(sc, [model] * seeds, list(range(seeds)), duration=duration,
                          grid=merge_run(sc, {}, duration)["t"])
    rates = {a: sc.runtime.rate_of(a) for a in sc.agent_ids}
    nets = [network_statistics(simulate_virtual(sc, seed=s, duration=duration, faults=model, progress=False).records,
                               rates, sc.runtime.speed) for s in range(seeds)]

    def total(net: dict, key: str) -> int:
        return sum(sum(a[key].values()) if key == "received" else a[key] for name, a in net["agents"].items()
                   if name != "leader")

    for key in ("received", "stale", "overwritten"):
        batch = np.array([total(network_of(sc, runs, b), key) for b in range(seeds)])
        _same_mean(batch, np.array([total(net, key) for net in nets]))


@pytest.mark.slow
def test_bursts_duplicates_and_jitter_have_the_distribution_of_the_agent_runner() -> None:
    sc = _load("paper-first-order", rate_hz=100.0)
    model = FaultModel(default=LinkFaults(delay=Constant(0.02), jitter=0.015, duplicate=0.3,
                                          loss=GilbertElliott(p_gb=0.05, p_bg=0.3, loss_good=0.02, loss_bad=0.9)))
    batch, agents = _metric_over_seeds(sc, model, seeds=20, duration=5.0)
    _same_mean(batch, agents)


def test_the_compiled_loops_are_cached_on_disk_once_warmed_up(tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    # The CLI says when a run is about to compile (the first use on a machine) from to_compile's answer. A fresh
    # kernel directory: the tick is compiled here, whatever ran before in this process or on this machine.
    from lftrack.agents.batch import _compiled, _kernels
    from lftrack.agents.batch.engine import to_compile, warm_up

    if not _kernels.caching():
        pytest.skip("numba keeps no disk cache here (no writable cache directory): every process compiles")
    monkeypatch.setenv("LFTRACK_KERNEL_DIR", str(tmp_path / "kernels"))
    monkeypatch.setattr(_compiled, "_LOADED", {})
    sc = _load("paper-second-order")
    assert to_compile([sc]) in (["second-order"], ["second-order", "the loops over links"])
    warm_up(sc)
    assert to_compile([sc]) == []


def test_what_cannot_be_batched_is_named() -> None:
    sc = _load("paper-first-order")
    assert unbatchable(sc) == []
    assert unbatchable(dataclasses.replace(sc, runtime=dataclasses.replace(sc.runtime, jitter=0.1))) == ["tick jitter"]
    assert unbatchable(sc, [FaultModel(crashes=(Crash("f2", 1.0, 2.0),))]) == ["crashes (and restarts)"]
    assert unbatchable(sc, [FaultModel(clock_offsets={"f1": 0.01})]) == ["clock offsets"]
    rates = dataclasses.replace(sc.runtime, rates={"leader": 100.0})
    assert unbatchable(dataclasses.replace(sc, runtime=rates)) == ["agents tick at different rates"]
    relay = scenarios.load("paper-first-order")
    from lftrack.agents.sweep_axes import with_algorithm

    assert "per-sender views" in unbatchable(with_algorithm(relay, "leader-relay"))[0]
    with pytest.raises(ValueError, match=r"tick jitter.*agent runner"):
        simulate_batch(dataclasses.replace(sc, runtime=dataclasses.replace(sc.runtime, jitter=0.1)), [FaultModel()],
                       [0], duration=1.0, grid=np.arange(0, 1.0, 0.01))


_PLAIN_PYTHON = """
import sys
sys.modules["numba"] = None  # as if it could not be imported
import numpy as np
from lftrack.agents.batch import _kernels
assert _kernels.UNCOMPILED and not hasattr(_kernels.receive, "py_func")
exec(sys.argv[1])
np.savez(sys.argv[2], *records, *counts)
"""
_BATCH = """
import dataclasses
from lftrack import scenarios
from lftrack.agents.batch import simulate_batch
from lftrack.agents.runtime.results import merge_run
from lftrack.transport.faults import Bernoulli, Constant, FaultModel, LinkFaults, Uniform
sc = scenarios.load("paper-first-order")
models = [FaultModel(default=LinkFaults(delay=Uniform(0.0, 0.04), loss=Bernoulli(0.2), duplicate=0.3)),
          FaultModel(default=LinkFaults(delay=Constant(0.02)))]
runs = simulate_batch(sc, models, [3, 4], duration=1.5, grid=merge_run(sc, {}, 1.5)["t"])
records = [runs.followers[q] for q in sorted(runs.followers)]
counts = [box.counts for box in runs.boxes.values()] + [runs.faults[q] for q in sorted(runs.faults)]
"""


def test_without_numba_the_loops_run_as_plain_python_with_the_same_results(tmp_path: Path) -> None:
    # A numpy newer than the installed numba supports makes `import numba` fail: the engine still runs.
    out = tmp_path / "plain.npz"
    subprocess.run([sys.executable, "-c", _PLAIN_PYTHON, _BATCH, str(out)], check=True, timeout=240,
                   stdin=subprocess.DEVNULL)
    scope: dict = {}
    exec(_BATCH, scope)
    plain = np.load(out)
    compiled = [*scope["records"], *scope["counts"]]
    assert len(plain.files) == len(compiled)
    for j, value in enumerate(compiled):
        np.testing.assert_array_equal(plain[f"arr_{j}"], value)
    assert scope["counts"][0][0].sum() > 0 and scope["counts"][0][1].sum() > 0  # copies received, and stale


@pytest.mark.parametrize(("sends", "counts"), [
    ({10: 0.035, 11: 0.005, 12: 0.0195}, [2, 1, 0]),  # 10, 12 at tick 14, after 11 at 12: 10 is stale either way
    ({10: 0.040, 11: 0.005, 12: 0.012}, [2, 1, 0]),
    ({10: 0.035, 12: 0.0195}, [2, 0, 1]),  # 10 first: received, then 12 received and overwrites it unused
    ({10: 0.040, 12: 0.012}, [1, 1, 0]),  # 12 first: 10 is stale
], ids=["older first", "newer first", "both new, older first", "both new, newer first"])
def test_copies_used_at_one_tick_are_counted_in_their_order_of_arrival(sends: dict[int, float],
                                                                      counts: list[int]) -> None:
    # One link, 100 Hz, copies sent at ticks 10, 11, 12 with these delays (s): FollowerCore.on_message's counts.
    from lftrack.agents.batch import _kernels
    from lftrack.agents.batch._links import Mailbox, use_after

    alive = np.ones((1, 1), dtype=bool)
    box = Mailbox(("x",), (1, 1, 1), 6, np.zeros((6, 1, 1, 1, 1)), np.zeros((1, 1), dtype=np.int64), alive)
    t, ages, one = np.arange(30) / 100.0, np.empty((1, 1, 1), dtype=np.int32), np.ones((1, 1, 1), dtype=bool)
    for k in range(16):
        _kernels._arrive(k, t, -1.0, box.arrays, alive, ages)
        if k in sends:
            delay = np.full((1, 1, 1), sends[k])
            _kernels.post(k, t[k], one, use_after(delay, 100.0), delay, box.in_flight, 0)
    assert box.held[0, 0, 0] == 12
    assert [int(box.counts[q][0, 0, 0]) for q in range(3)] == counts  # received, stale, overwritten
