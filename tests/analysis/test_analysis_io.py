"""npz and CSV round trips of run timeseries."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from lftrack.agents.analysis import TimeseriesError, load_csv, load_npz, save_csv, save_npz
from lftrack.agents.analysis.timeseries_io import META_KEY

from .synthetic import RunFactory


def _assert_same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k], dtype=float), np.asarray(b[k], dtype=float), err_msg=k)


@pytest.mark.parametrize("order", [1, 2])
def test_npz_round_trip(run_factory: RunFactory, tmp_path: Path, order: int) -> None:
    ts, meta = run_factory(order=order, dim=2)
    ts["x0_hat"][:3] = np.nan
    meta["params"]["L"] = np.eye(3)  # numpy values in metadata are stored as lists
    path = tmp_path / "run.npz"
    save_npz(path, ts, meta)
    back, meta_back = load_npz(path)
    _assert_same(ts, back)
    assert next(iter(back)) == "t"
    assert meta_back["params"]["L"] == np.eye(3).tolist()
    assert {k: v for k, v in meta_back.items() if k != "params"} == {
        k: v for k, v in meta.items() if k != "params"
    }
    with np.load(path) as raw:
        assert raw.files[0] == "t" and META_KEY in raw.files


def test_npz_rejects_reserved_key(run_factory: RunFactory, tmp_path: Path) -> None:
    ts, meta = run_factory()
    ts[META_KEY] = np.zeros(1)
    with pytest.raises(TimeseriesError, match="reserved"):
        save_npz(tmp_path / "x.npz", ts, meta)
    assert list(tmp_path.iterdir()) == []


def test_csv_layout(run_factory: RunFactory, tmp_path: Path) -> None:
    ts, meta = run_factory(order=1, n=2, steps=5, hats=False, gain=False)
    path = tmp_path / "run.csv"
    save_csv(path, ts, meta)
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["t", "x0", "u0", "f1_x", "f1_u", "f2_x", "f2_u"]
    assert len(rows) == 1 + 5
    assert float(rows[2][0]) == ts["t"][1]
    assert float(rows[3][5]) == ts["x"][2, 1, 0]


@pytest.mark.parametrize(("order", "dim"), [(1, 1), (2, 1), (2, 3)])
def test_csv_round_trip(run_factory: RunFactory, tmp_path: Path, order: int, dim: int) -> None:
    ts, meta = run_factory(order=order, dim=dim, steps=31)
    ts["u0_hat"][:4, 1] = np.nan
    path = tmp_path / "run.csv"
    save_csv(path, ts, meta)
    if dim > 1:
        assert path.read_text().splitlines()[0].startswith("t,x0_0,x0_1,x0_2,")
    _assert_same(ts, load_csv(path, meta))


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    x=hnp.arrays(
        np.float64,
        st.tuples(st.integers(1, 6), st.integers(1, 3), st.integers(1, 2)),
        elements=st.floats(allow_infinity=False, width=64),
    ),
)
def test_csv_round_trip_is_exact(tmp_path: Path, x: np.ndarray) -> None:
    steps, n, dim = x.shape
    ts = {"t": np.arange(steps, dtype=float), "x0": x[:, 0, :] * 0.5, "x": x}
    meta = {"followers": [f"agent_{i}" for i in range(n)], "dim": dim}  # ids may contain "_"
    path = tmp_path / "prop.csv"
    save_csv(path, ts, meta)
    _assert_same(ts, load_csv(path, meta))
