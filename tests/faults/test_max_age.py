"""``[runtime] max_age``: a neighbour that died for good stops pulling the others off the leader.

Without it a crashed follower's last estimates stay in its neighbours' mailboxes forever and act like a
second, stationary leader. With ``max_age`` (opt-in) values older than that count as not heard, and the
rest of the graph (here the path f1-f2-f3-f4 with the leader at f1, still globally reachable) tracks.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.runtime.results import merge_run
from lftrack.agents.runtime.virtual import simulate_virtual
from lftrack.transport.faults import Crash, FaultModel


def _tail_error_without_f5(max_age: float | None) -> tuple[float, dict]:
    sc = scenarios.load("paper-first-order")
    sc = dataclasses.replace(sc, runtime=dataclasses.replace(sc.runtime, rate_hz=100.0, max_age=max_age))
    run = simulate_virtual(sc, duration=60.0, faults=FaultModel(crashes=(Crash("f5", 10.0),)), progress=False)
    ts = merge_run(sc, run.records, 60.0)
    err = np.abs(ts["x"][:, :4, 0] - ts["x0"][:, None, 0])
    stats = {a: next(r for r in reversed(recs) if r["k"] == "stats") for a, recs in run.records.items()}
    return float(np.nanmax(err[ts["t"] >= 40.0])), stats


def test_max_age_forgets_a_dead_neighbour() -> None:
    stuck, _ = _tail_error_without_f5(None)
    forgot, stats = _tail_error_without_f5(0.5)
    assert stuck > 2.0  # measured 3.67: f1 and f4 are held towards f5's frozen estimates
    assert forgot < 0.6  # measured 0.41, the level of a fault-free 100 Hz run
    assert stats["f1"]["expired"] >= 1 and stats["f4"]["expired"] >= 1 and stats["f2"]["expired"] == 0


def test_max_age_is_validated(tmp_path: Path) -> None:
    text = Path(scenarios.shipped()["paper-first-order"]).read_text().replace("[runtime]", "[runtime]\nmax_age = -1")
    (tmp_path / "s.toml").write_text(text)
    with pytest.raises(scenarios.ScenarioError) as info:
        scenarios.load(tmp_path / "s.toml")
    assert info.value.key == "runtime.max_age"
