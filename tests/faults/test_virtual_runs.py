"""Virtual-time runs of the paper's first-order scenario: deterministic, close to the ideal, honest counters."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from lftrack.agents.runtime.virtual import simulate_virtual
from lftrack.agents.testing import RunResult, loss_rate, run, tail_error, window_error
from lftrack.scenarios import Scenario, parse_network
from lftrack.transport.faults import Bernoulli, Constant, FaultModel, LinkFaults, Uniform

pytestmark = pytest.mark.timeout(120)

NOISY = FaultModel(default=LinkFaults(delay=Uniform(0.0, 0.03), loss=Bernoulli(0.2), duplicate=0.1))


def fingerprint(result: RunResult) -> bytes:
    """Every recorded value, bit for bit."""
    ts = result.timeseries
    return b"".join(np.ascontiguousarray(ts[k]).tobytes() for k in sorted(ts)) + json.dumps(
        result.records, sort_keys=True).encode()


def test_same_seed_bit_identical_other_seed_different(paper: Scenario) -> None:
    jittery = dataclasses.replace(paper, runtime=dataclasses.replace(paper.runtime, jitter=0.3))
    a, b, c = (run(jittery, faults=NOISY, duration=4.0, seed=s) for s in (1, 1, 2))
    assert fingerprint(a) == fingerprint(b) and a.fault_events == b.fault_events
    assert fingerprint(a) != fingerprint(c)
    assert a.faults is not None and a.faults.lost > 0 and a.faults.duplicated > 0 and a.faults.reordered > 0


def test_fault_free_run_tracks_and_stays_close_to_the_ideal_of_the_same_tick(clean_run: RunResult) -> None:
    """Tolerances and why.

    Each agent uses what its neighbours sent at their previous tick (message age exactly one tick: the
    price of exchanging values asynchronously), whereas the ideal Euler run of the same tick uses the
    neighbours' values of the same step. That lag is a perturbation of order one tick: it about doubles
    the steady error of the ideal run at 100 Hz (measured 2.1x; 0.45 vs 0.21) and the trajectories differ
    by at most 0.27 (rms 0.13) while x0 sweeps 3.2. Bounds: 2.5x the ideal tail, deviation max 0.35 / rms 0.18.
    """
    m = clean_run.metrics
    ages = m["network"]["message_age_s"]
    assert ages["p50"] == pytest.approx(0.01, abs=1e-9) and ages["max"] == pytest.approx(0.01, abs=1e-9)
    assert all(link["lost"] == 0 for link in m["network"]["links"].values())
    ideal_tail = m["ideal"]["tracking_tail_max"]
    assert tail_error(clean_run) < 2.5 * ideal_tail and tail_error(clean_run) < 0.6
    assert m["deviation_from_ideal"]["x"]["max"] < 0.35 and m["deviation_from_ideal"]["x"]["rms"] < 0.18
    # bounded, not drifting: the error envelope of the last 10 s is no larger than that of the 10 s before
    assert window_error(clean_run, 50, 60).max() < 1.1 * window_error(clean_run, 40, 50).max()


def test_the_deviation_from_the_ideal_is_of_the_order_of_the_tick(paper: Scenario) -> None:
    """Halving the tick about halves the deviation (the one-tick lag is the only difference)."""
    dev = {}
    for hz in (100.0, 200.0):
        sc = dataclasses.replace(paper, runtime=dataclasses.replace(paper.runtime, rate_hz=hz))
        dev[hz] = run(sc, faults=FaultModel.none(), duration=10.0).metrics["deviation_from_ideal"]["x"]["rms"]
    assert 1.5 < dev[100.0] / dev[200.0] < 2.6


def test_tracking_error_grows_with_delay_and_stays_bounded(paper: Scenario, clean_run: RunResult) -> None:
    tails = {0.0: tail_error(clean_run)}
    for delay in (0.05, 0.2):
        result = run(paper, faults=FaultModel(default=LinkFaults(delay=Constant(delay))), duration=40.0)
        tails[delay] = tail_error(result)
        # the delay rule: a delay of exactly m ticks is used after exactly m ticks (it was m + 1 by rounding)
        assert result.metrics["network"]["message_age_s"]["p50"] == pytest.approx(delay, abs=1e-6)
        # bounded: the last 10 s are no worse than the 10 s before (no growing oscillation)
        assert window_error(result, 30, 40).max() < 1.1 * window_error(result, 20, 30).max()
    assert tails[0.0] < tails[0.05] < tails[0.2] < 2.5  # measured 0.45 < 1.16 < 1.80


def test_measured_bernoulli_loss_matches_p(paper: Scenario) -> None:
    p = 0.2
    result = run(paper, faults=FaultModel(default=LinkFaults(loss=Bernoulli(p))), duration=10.0)
    sent = sum(sum(result.stats(a)["sent"].values()) for a in result.records)
    assert sent == 11 * 1001  # 11 directed links, ticks at 0, 0.01, ..., 10.0
    sd = math.sqrt(p * (1 - p) / sent)
    assert abs(loss_rate(result) - p) < 4.5 * sd  # the agents' counters (sent vs received) ...
    assert result.faults is not None and result.faults.lost == round(loss_rate(result) * sent)  # ... = the faults
    for src, dst in (("leader", "f1"), ("f3", "f4")):
        assert abs(loss_rate(result, src, dst) - p) < 4.5 * math.sqrt(p * (1 - p) / 1001)


def test_duplicates_and_reordering_are_counted_end_to_end(paper: Scenario) -> None:
    """Every copy that reaches a follower is either taken (received) or refused as stale (seq not newer)."""
    model = FaultModel(default=LinkFaults(delay=Uniform(0.0, 0.05), duplicate=0.3))
    result = simulate_virtual(paper, faults=model, duration=5.0, progress=False)
    stats = [next(r for r in recs if r["k"] == "stats") for recs in result.records.values()]
    received, stale = sum(sum(s["received"].values()) for s in stats), sum(s["stale"] for s in stats)
    fs = result.fault_statistics
    assert fs.duplicated > 0 and fs.reordered > 0 and fs.lost == fs.partitioned == 0
    assert received + stale == fs.forwarded == fs.offered + fs.duplicated
    assert stale >= fs.duplicated  # each duplicate pair leaves one stale copy; overtaken messages add more
    kinds = {e["kind"] for e in result.fault_events}
    assert kinds == {"duplicated", "reordered"}
    per_link = next(r for r in result.records["f1"] if r["k"] == "stats")["faults"]
    assert set(per_link) == {"f2", "f5"} and per_link["f2"]["duplicated"] > 0


def test_a_clock_offset_shifts_stamps_and_ages(paper: Scenario) -> None:
    result = simulate_virtual(paper, faults=FaultModel(clock_offsets={"f2": 0.05}), duration=2.0, progress=False)
    # f2's clock is 50 ms ahead: what it stamps looks 40 ms "from the future" to f1, and f1's looks 60 ms old
    ages_f1 = [r["age"]["f2"] for r in result.records["f1"] if r["k"] == "tick" and "f2" in r["age"] and r["t"] < 1.9]
    ages_f2 = [r["age"]["f1"] for r in result.records["f2"] if r["k"] == "tick" and "f1" in r["age"]]
    assert len(ages_f1) > 180 and np.allclose(ages_f1, 0.01 - 0.05) and np.allclose(ages_f2, 0.01 + 0.05)
    # both tick on the true-time grid and stop when their own clock reads the end: f2 reads 0.05 .. 2.0
    assert result.records["f1"][-1]["ticks"] == 201 and result.records["f2"][-1]["ticks"] == 196
    start = next(r for r in result.records["f2"] if r["k"] == "event")
    assert start["what"] == "start" and start["offset"] == 0.05 and start["t"] == pytest.approx(0.05)


def test_the_run_directory_is_the_one_real_runs_leave(paper: Scenario, tmp_path) -> None:
    result = run(paper, faults=NOISY, duration=3.0, seed=5, out=tmp_path / "run")
    out = tmp_path / "run"
    for name in ("timeseries.npz", "timeseries.csv", "metrics.json", "report.md", "scenario.json", "status.json",
                 "faults.json", "fault_events.jsonl", "figure3.png"):
        assert (out / name).stat().st_size > 0, name
    assert sorted(p.name for p in (out / "agents").iterdir()) == sorted(  # scenario.json: what replay rebuilds from
        ["scenario.json", *(f"{a}.telemetry" for a in paper.agent_ids)])
    assert json.loads((out / "status.json").read_text())["state"] == "complete"
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["virtual"]["seed"] == 5 and metrics["faults"]["statistics"]["lost"] > 0
    faults = json.loads((out / "faults.json").read_text())
    assert parse_network(faults["model"], agents=paper.agent_ids, source="faults.json") == NOISY
    lines = (out / "fault_events.jsonl").read_text().splitlines()
    assert len(lines) == sum(faults["statistics"][k] for k in ("lost", "duplicated", "reordered"))
    assert result.records == run(paper, faults=NOISY, duration=3.0, seed=5).records
