"""One analysis for every distributed run: summarize, the run directory, sweep rows and the pytest helpers agree."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lftrack import scenarios
from lftrack.agents import sweep
from lftrack.agents.rundir import RunDir
from lftrack.agents.runtime.results import analyse_run, ideal_reference, write_distributed_run
from lftrack.agents.runtime.virtual import VirtualRun, simulate_virtual, summarize
from lftrack.agents.testing import RunResult, d_growth, ratio_to_ideal, tail_error
from lftrack.scenarios import Scenario

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def short() -> tuple[Scenario, VirtualRun]:
    """5 s of the paper's first-order scenario in virtual time (shorter than the tail window: judged whole)."""
    sc = scenarios.load("paper-first-order")
    return sc, simulate_virtual(sc, duration=5, progress=False)


def test_summarize_run_directory_and_sweep_row_agree(short: tuple[Scenario, VirtualRun], tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    sc, result = short
    ts, in_memory = summarize(sc, result.records, duration=result.duration)
    with RunDir(tmp_path / "run", "virtual") as rundir:
        returned = write_distributed_run(rundir, sc, result.records, kind="virtual", duration=result.duration)
    on_disk = json.loads((tmp_path / "run" / "metrics.json").read_text())
    monkeypatch.setattr(sweep, "simulate_virtual", lambda *args, **kwargs: result)  # the sweep row of these records
    row = sweep.run_cell(sc, 0.0, 0.0, 0, result.duration)
    helper = RunResult(sc, in_memory, ts, result.records)

    tail = in_memory["tracking"]["tail_max"]
    assert 0 < tail < 10
    assert returned["tracking"]["tail_max"] == on_disk["tracking"]["tail_max"] == row["tail_error"] == tail
    assert tail_error(helper) == tail == max(in_memory["tracking"]["tail_max_per_follower"].values())
    assert on_disk["tracking"]["tail_max_per_follower"] == in_memory["tracking"]["tail_max_per_follower"]
    assert row["d_growth"] == d_growth(helper) == max(on_disk["d"]["growth_last_tail"])
    assert not row["diverged"] and row["status"] == "ok"
    assert on_disk["ideal"] == in_memory["ideal"]  # the ideal of the same tick, with its own tail
    ideal_row = sweep._ideal(sc, ideal_reference(sc, result.duration))
    assert ideal_row["tail_error"] == in_memory["ideal"]["tracking_tail_max"]
    assert ratio_to_ideal(helper) == tail / ideal_row["tail_error"]
    assert on_disk["deviation_from_ideal"] == in_memory["deviation_from_ideal"]
    assert on_disk["network"]["links"] == in_memory["network"]["links"]


def test_a_given_ideal_or_time_series_is_reused(short: tuple[Scenario, VirtualRun]) -> None:
    sc, result = short
    own = analyse_run(sc, result.records, duration=result.duration, kind="virtual")
    shared = analyse_run(sc, result.records, duration=result.duration, kind="virtual", ideal=own.ideal, ts=own.ts)
    assert shared.metrics == own.metrics and shared.meta == own.meta and not own.diverged
    assert own.meta["kind"] == "virtual" and own.metrics["ideal"]["dt"] == 1 / sc.runtime.rate_of("f1")
    broken = {**own.ts, "x": own.ts["x"].copy()}
    broken["x"][-1, 2] = float("nan")  # f3 without data at the end: not finite in the tail window
    assert analyse_run(sc, result.records, duration=result.duration, kind="virtual", ideal=own.ideal,
                       ts=broken).diverged
