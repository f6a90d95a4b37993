"""Defining properties of error signals, settling times and run metrics."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from lftrack.agents.analysis import (
    TAIL_WINDOW_S,
    TimeseriesError,
    compute_metrics,
    error_signals,
    settling_time,
    tail_per_follower,
    write_metrics,
)

from .synthetic import RunFactory


def test_exponential_decay_settles_at_ln20() -> None:
    t = np.linspace(0.0, 10.0, 10_001)
    ts = settling_time(t, np.exp(-t), 0.05)
    assert ts is not None
    assert math.log(20.0) <= ts <= math.log(20.0) + (t[1] - t[0])


@settings(max_examples=60, deadline=None)
@given(
    rate=st.floats(0.2, 5.0),
    threshold=st.floats(1e-3, 0.5),
    steps=st.integers(50, 3000),
)
def test_settling_time_of_decay_is_within_one_step(rate: float, threshold: float, steps: int) -> None:
    exact = math.log(1.0 / threshold) / rate
    t = np.linspace(0.0, 2.0 * exact + 1.0, steps)
    ts = settling_time(t, np.exp(-rate * t), threshold)
    assert ts is not None
    assert exact - 1e-12 <= ts <= exact + (t[1] - t[0]) + 1e-12


def test_none_when_signal_ends_above() -> None:
    t = np.linspace(0.0, 5.0, 101)
    assert settling_time(t, 0.01 * np.exp(t), 0.05) is None
    assert settling_time(t, np.full_like(t, 0.05), 0.05) is None  # "below" is strict


def test_always_below_settles_at_start_and_nonuniform_grid() -> None:
    t = np.array([0.0, 0.1, 0.5, 2.0, 2.1, 7.0])
    assert settling_time(t, np.zeros(6), 0.1) == 0.0
    assert settling_time(t, np.array([1, 1, 1, 0, 0, 0]), 0.1) == 2.0


def test_nan_counts_as_not_settled() -> None:
    t = np.linspace(0.0, 10.0, 11)
    err = np.zeros((11, 2))
    err[:3, 0] = np.nan  # no data yet
    assert settling_time(t, err, 0.1) == 3.0
    err[7, 1] = np.nan  # a dropout after convergence resets the clock
    assert settling_time(t, err, 0.1) == 8.0
    err[-1, 0] = np.nan
    assert settling_time(t, err, 0.1) is None


@settings(max_examples=60, deadline=None)
@given(
    err=hnp.arrays(
        np.float64,
        hnp.array_shapes(min_dims=2, max_dims=2, min_side=1, max_side=12),
        elements=st.floats(0.0, 1.0) | st.just(math.nan),
    )
)
def test_settling_of_group_is_latest_follower(err: np.ndarray) -> None:
    t = np.arange(err.shape[0], dtype=float)
    group = settling_time(t, err, 0.5)
    each = [settling_time(t, err[:, i], 0.5) for i in range(err.shape[1])]
    done = [e for e in each if e is not None]
    assert group == (max(done) if len(done) == len(each) else None)


def test_settling_time_rejects_unsorted_time() -> None:
    with pytest.raises(TimeseriesError, match="non-decreasing"):
        settling_time(np.array([0.0, 2.0, 1.0]), np.zeros(3), 0.1)
    with pytest.raises(TimeseriesError, match="shape"):
        settling_time(np.arange(3.0), np.zeros(4), 0.1)


@pytest.mark.parametrize("dim", [1, 3])
def test_error_signals_are_euclidean_norms(run_factory: RunFactory, dim: int) -> None:
    ts, _ = run_factory(order=2, n=3, dim=dim)
    errs = error_signals(ts)
    assert set(errs) == {
        "tracking",
        "velocity",
        "x0_estimation",
        "u0_estimation",
        "v0_estimation",
        "v_estimation",
    }
    expected = np.exp(-ts["t"])[:, None] * np.arange(1, 4)[None, :] * math.sqrt(dim)
    for err in errs.values():
        assert err.shape == (ts["t"].size, 3)
        np.testing.assert_allclose(err, expected, rtol=1e-12, atol=1e-15)


def test_error_signals_skip_absent_keys_and_check_dims(run_factory: RunFactory) -> None:
    ts, _ = run_factory(order=1, hats=False)
    assert set(error_signals(ts)) == {"tracking"}
    ts["x"] = np.zeros((ts["t"].size, 3, 2))
    with pytest.raises(TimeseriesError, match="dims must match"):
        error_signals(ts)


def test_compute_metrics(run_factory: RunFactory) -> None:
    ts, meta = run_factory(order=1, n=4, steps=2001, duration=20.0)
    m = compute_metrics(ts, meta, thresholds=(0.2, 0.05), tail=5.0)
    dt = meta["dt"]
    for name in ("tracking", "x0_estimation", "u0_estimation"):
        q = m[name]
        for th in (0.2, 0.05):
            st_ = q["settling_time"][f"{th:g}"]
            assert math.log(4.0 / th) <= st_ <= math.log(4.0 / th) + dt
        assert q["tail_max"] == pytest.approx(4.0 * math.exp(-15.0))
        assert q["final_max"] == pytest.approx(4.0 * math.exp(-20.0))
        assert q["tail_window"] == 5.0
    assert "velocity" not in m
    assert m["d"]["final"] == pytest.approx([1.0 - math.exp(-20.0)] * 4)
    assert m["d"]["growth_last_tail"] == pytest.approx([math.exp(-15.0) - math.exp(-20.0)] * 4)
    assert m["d"]["max"] == pytest.approx(1.0 - math.exp(-20.0))
    assert (m["duration"], m["dt"], m["method"], m["algorithm"]) == (20.0, dt, "rk4", "yan-fang")
    assert m["params"] == meta["params"]
    json.dumps(m)  # JSON-ready (NaN aside)


def test_tail_per_follower_is_euclidean_and_clipped_to_the_run() -> None:
    """dim 2: an offset (0.6 c, 0.8 c) has norm c (max-abs would say 0.8 c); a 4 s run is judged whole."""
    t = np.linspace(0.0, 4.0, 401)
    x0 = np.stack([np.sin(t), np.cos(t)], axis=1)
    c = np.array([0.1, 0.5, 0.2])
    x = x0[:, None, :] + c[None, :, None] * np.array([0.6, 0.8])
    x[t < 1.0] += 10.0  # a large start, inside the (clipped) window
    x[t > 3.99, 2] = np.nan  # f3 misses the last sample
    ts = {"t": t, "x0": x0, "x": x}
    m = compute_metrics(ts, {"followers": ["f1", "f2", "f3"]})
    q = m["tracking"]
    assert q["tail_window"] == TAIL_WINDOW_S == 20.0  # nominal; the 4 s run is its own tail
    assert q["tail_max_per_follower"] == pytest.approx(
        {f"f{i + 1}": math.hypot(10.0 + 0.6 * ci, 10.0 + 0.8 * ci) for i, ci in enumerate(c)})
    assert q["tail_max"] == pytest.approx(max(q["tail_max_per_follower"].values()))
    assert q["tail_coverage_per_follower"] == {"f1": 1.0, "f2": 1.0, "f3": pytest.approx(400 / 401)}
    late, coverage = tail_per_follower(t, error_signals(ts)["tracking"], tail=2.0)
    assert late == pytest.approx(list(c)) and coverage[:2] == [1.0, 1.0] and coverage[2] < 1.0
    with pytest.raises(ValueError, match="tail window"):
        tail_per_follower(t, error_signals(ts)["tracking"], tail=-1.0)


def test_compute_metrics_baseline_has_no_gain(run_factory: RunFactory) -> None:
    ts, meta = run_factory(order=2, hats=False, gain=False)
    m = compute_metrics(ts, meta)
    assert "d" not in m
    assert {"tracking", "velocity"} <= set(m)
    assert "u0_estimation" not in m


def _strict_load(path: Path) -> object:
    def reject(name: str) -> object:
        raise AssertionError(f"non-JSON constant {name} in metrics file")

    return json.loads(path.read_text(encoding="utf-8"), parse_constant=reject)


def test_metrics_json_has_null_not_nan(run_factory: RunFactory, tmp_path: Path) -> None:
    ts, meta = run_factory(order=1)
    ts["u0_hat"][:] = np.nan  # an agent that never reported
    m = compute_metrics(ts, meta)
    assert math.isnan(m["u0_estimation"]["tail_max"])
    path = tmp_path / "out" / "metrics.json"
    write_metrics(path, m)
    data = _strict_load(path)
    assert isinstance(data, dict)
    assert data["u0_estimation"]["tail_max"] is None
    assert data["u0_estimation"]["settling_time"]["0.05"] is None
    text = path.read_text(encoding="utf-8")
    assert "NaN" not in text
    assert list(data) == sorted(data)
    assert [p.name for p in path.parent.iterdir()] == ["metrics.json"]  # no temporary file left over
