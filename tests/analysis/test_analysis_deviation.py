"""deviation_from_ideal: zero for identical runs, the shift for shifted ones."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lftrack.agents.analysis import TimeseriesError, deviation_from_ideal

from .synthetic import RunFactory


def test_identical_runs_deviate_by_zero(run_factory: RunFactory) -> None:
    ts, _ = run_factory(order=2)
    dev = deviation_from_ideal(ts, ts)
    assert set(dev) == {"x", "v", "u", "x0_hat", "u0_hat", "v0_hat", "v_hat"}
    for entry in dev.values():
        assert entry["max"] == 0.0 and entry["rms"] == 0.0
        assert entry["samples"] == ts["t"].size * 3
        assert set(entry["per_follower"]) == {"f1", "f2", "f3"}


@settings(max_examples=40, deadline=None)
@given(shift=st.lists(st.floats(-5.0, 5.0), min_size=2, max_size=2))
def test_constant_shift_is_recovered(shift: list[float]) -> None:
    t = np.linspace(0.0, 4.0, 41)
    ideal = {"t": t, "x": np.sin(t)[:, None, None] * np.ones((1, 2, 2))}
    run = {"t": t, "x": ideal["x"] + np.array(shift)}
    dev = deviation_from_ideal(run, ideal, followers=["a", "b"])
    size = math.hypot(*shift)
    assert dev["x"]["max"] == pytest.approx(size, abs=1e-12)
    assert dev["x"]["rms"] == pytest.approx(size, abs=1e-12)
    assert dev["x"]["per_follower"]["b"]["max"] == pytest.approx(size, abs=1e-12)


def test_interpolates_ideal_onto_a_nonuniform_grid() -> None:
    t_ideal = np.linspace(0.0, 10.0, 11)
    ramp = (2.0 * t_ideal)[:, None, None]
    t_run = np.array([0.0, 0.3, 1.7, 4.25, 9.9])
    exact = {"t": t_run, "x": (2.0 * t_run)[:, None, None]}
    assert deviation_from_ideal(exact, {"t": t_ideal, "x": ramp})["x"]["max"] == pytest.approx(0.0, abs=1e-12)
    delayed = {"t": t_run, "x": (2.0 * (t_run - 0.25))[:, None, None]}  # a run lagging by 0.25 s
    dev = deviation_from_ideal(delayed, {"t": t_ideal, "x": ramp})["x"]
    assert dev["max"] == pytest.approx(0.5) and dev["rms"] == pytest.approx(0.5)


def test_nan_and_out_of_range_samples_are_skipped() -> None:
    t = np.linspace(0.0, 1.0, 11)
    ideal = {"t": t, "x": np.zeros((11, 1, 1))}
    run_t = np.linspace(0.0, 2.0, 21)
    run = {"t": run_t, "x": np.ones((21, 1, 1))}
    run["x"][:5] = np.nan
    dev = deviation_from_ideal(run, ideal)["x"]
    assert dev["samples"] == 6  # t = 0.5 ... 1.0
    assert dev["max"] == 1.0


def test_only_common_keys_and_shape_check(run_factory: RunFactory) -> None:
    ts, _ = run_factory(order=1)
    base, _ = run_factory(order=1, hats=False)
    assert set(deviation_from_ideal(ts, base)) == {"x", "u"}
    other, _ = run_factory(order=1, n=2)
    with pytest.raises(TimeseriesError, match="ideal has"):
        deviation_from_ideal(ts, other)
