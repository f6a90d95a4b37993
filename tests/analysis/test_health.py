"""``metrics["health"]``: each warning fires on a case that must warn and stays quiet on one that must not."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from lftrack.agents.analysis import compute_metrics
from lftrack.agents.analysis.health import D_RATE_WARN, assess, baseline_name, steady_window

from .synthetic import RunFactory


def codes(health: dict[str, Any]) -> list[str]:
    return [w["code"] for w in health["warnings"]]


def with_gain(run_factory: RunFactory, d_of_t: Any, duration: float = 60.0) -> tuple[dict, dict]:
    ts, meta = run_factory(order=1, n=3, steps=int(duration * 10) + 1, duration=duration)
    ts["d"] = np.broadcast_to(d_of_t(ts["t"])[:, None, None], ts["d"].shape).copy()
    return ts, meta


def test_the_steady_window_is_the_tail_but_never_more_than_half_the_run() -> None:
    assert steady_window(np.linspace(0, 60, 61)) == 20.0
    assert steady_window(np.linspace(0, 20, 21)) == 10.0  # a 20 s run: its start-up is not its steady state
    assert steady_window(np.linspace(5, 9, 41)) == 2.0


def test_a_gain_growing_linearly_warns(run_factory: RunFactory) -> None:
    ts, meta = with_gain(run_factory, lambda t: 0.02 * t)
    health = assess(ts, compute_metrics(ts, meta), meta)
    assert codes(health) == ["d_unbounded"] and health["status"] == "warnings"
    assert health["d_growth"]["max_rate"] == pytest.approx(0.02)
    assert health["d_growth"]["unbounded"] == ["f1", "f2", "f3"]
    assert "0.02 /s" in health["warnings"][0]["message"]


def test_an_accelerating_gain_warns_a_converging_or_slow_one_does_not(run_factory: RunFactory) -> None:
    ts, meta = with_gain(run_factory, lambda t: np.exp(t / 20.0))
    assert codes(assess(ts, compute_metrics(ts, meta), meta)) == ["d_unbounded"]
    for d in (lambda t: 5.0 * (1.0 - np.exp(-t / 10.0)),  # fast at the end (0.03 /s) but slowing down
              lambda t: 0.5 * D_RATE_WARN * t,  # steady, but below the rate threshold
              lambda t: np.full_like(t, 0.7)):
        ts, meta = with_gain(run_factory, d)
        health = assess(ts, compute_metrics(ts, meta), meta)
        assert codes(health) == [] and health["status"] == "ok"


def test_worse_than_the_baseline_warns_and_a_baseline_is_not_compared_with_itself(run_factory: RunFactory) -> None:
    ts, meta = run_factory(order=1, n=2, steps=201, duration=20.0, gain=False)
    meta["algorithm"] = "first-order"
    ts["x"] = ts["x"] + 0.3  # a steady offset of 0.3
    good = {**ts, "x": ts["x"] + 0.5}  # the baseline's offset: 0.8
    bad = {**ts, "x": ts["x"] - 0.25}  # 0.05
    metrics = compute_metrics(ts, meta)
    health = assess(ts, metrics, meta, baseline=good)
    assert codes(health) == [] and health["baseline"]["ratio"] == pytest.approx(0.3 / 0.8, rel=1e-3)
    health = assess(ts, metrics, meta, baseline=bad)
    assert codes(health) == ["worse_than_baseline"] and "consensus-first-order" in health["warnings"][0]["message"]
    assert baseline_name("consensus-first-order", 1) is None and baseline_name("second-order", 2)
    meta["algorithm"] = "consensus-first-order"
    assert "skipped" in assess(ts, metrics, meta, baseline=bad)["baseline"]


def test_late_ticks_and_late_substeps_warn(run_factory: RunFactory) -> None:
    ts, meta = run_factory(order=1, n=2, gain=False)
    metrics = compute_metrics(ts, meta)
    agent = {"ticks": 1000, "on_time_fraction": 0.999, "missed_ticks": 0, "events": []}
    metrics["network"] = {"agents": {"leader": dict(agent), "f1": dict(agent), "f2": dict(agent)}}
    assert codes(assess(ts, metrics, meta)) == []
    metrics["network"]["agents"]["f1"] |= {"on_time_fraction": 0.9, "missed_ticks": 80}
    metrics["network"]["agents"]["f2"]["late_substeps"] = 60  # 6% of its ticks
    health = assess(ts, metrics, meta)
    assert codes(health) == ["late_ticks", "late_substeps"]
    assert health["warnings"][0]["message"].startswith("f1: 90.0% of ticks on time")
    assert health["timing"]["f2"]["late_substeps"] == 60 and health["timing"]["leader"]["late_substeps"] == 0


def test_missing_data_warns_unless_an_injected_crash_explains_it(run_factory: RunFactory) -> None:
    ts, meta = run_factory(order=1, n=3, steps=201, duration=20.0, gain=False)
    ts["x"][150:170, 1] = np.nan  # f2 silent from 15 s to 16.9 s
    metrics = compute_metrics(ts, meta)
    health = assess(ts, metrics, meta)
    assert codes(health) == ["missing_data"] and health["missing"] == {"f2": pytest.approx(20 / 101)}
    meta["faults"] = {"partitions": [], "crashes": [{"agent": "f2", "start": 15.0, "end": 16.8, "kind": "crash"}]}
    assert codes(assess(ts, metrics, meta)) == []
    meta["faults"]["crashes"][0]["agent"] = "f3"
    assert codes(assess(ts, metrics, meta)) == ["missing_data"]


def test_infinite_errors_and_diverged_agents_are_diverged(run_factory: RunFactory) -> None:
    ts, meta = run_factory(order=1, n=2, gain=False)
    ts["x"][-3, 0] = np.inf
    health = assess(ts, compute_metrics(ts, meta), meta)
    assert codes(health) == ["diverged"] and health["tracking_steady_max"] is None
    json.dumps(health, allow_nan=False)  # no NaN: every value without data is None
