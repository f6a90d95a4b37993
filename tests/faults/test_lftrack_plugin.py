"""The ``lftrack`` pytest plugin as a user meets it: the ``lftrack_run`` fixture and the helpers."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

import lftrack.agents.runtime.launch as launch
from lftrack.agents.runtime.virtual import run_virtual_to_dir
from lftrack.agents.testing import RunResult, d_growth, loss_rate, ratio_to_ideal, tail_error
from lftrack.agents.testing.plugin import LftrackRun
from lftrack.scenarios import Scenario
from lftrack.transport.faults import Bernoulli, FaultModel, LinkFaults


def test_the_plugin_is_registered(pytestconfig: pytest.Config) -> None:
    assert pytestconfig.pluginmanager.hasplugin("lftrack")


def test_lftrack_run_with_a_dict_spec(lftrack_run: LftrackRun, paper: Scenario) -> None:
    result = lftrack_run(paper, faults={"default": {"loss": 0.5}, "crash": [{"agent": "f5", "at": 2.0}]},
                         duration=4.0)
    assert isinstance(result, RunResult) and result.path is None
    assert result.timeseries["x"].shape == (401, 5, 1) and set(result.records) == set(paper.agent_ids)
    assert 0.4 < loss_rate(result, dst="f1") < 0.6 and result.faults is not None and result.faults.lost > 0
    assert [e["agent"] for e in result.events("crash")] == ["f5"] and result.events("crash", agent="f1") == []
    assert tail_error(result, tail=1.0) == np.inf  # f5 has no data after its crash ...
    assert np.isfinite(tail_error(result, tail=1.0, followers=["f1", "f2", "f3", "f4"]))  # ... the others do
    assert d_growth(result) >= 0
    assert result.metrics["tracking"]["tail_window"] == 20.0 and "deviation_from_ideal" in result.metrics


def test_lftrack_run_by_name_keeps_the_run_directory(lftrack_run: LftrackRun) -> None:
    model = FaultModel(default=LinkFaults(loss=Bernoulli(0.1)))
    result = lftrack_run("simplified-first-order", faults=model, duration=2.0, seed=3, keep_dir=True)
    assert result.path is not None and (result.path / "metrics.json").is_file()
    assert result.metrics["virtual"]["seed"] == 3 and result.timeseries["t"][-1] == 2.0
    assert result.stats("f1")["sent"]  # records were read back from the telemetry files
    in_memory = lftrack_run("simplified-first-order", faults=model, duration=2.0, seed=3)
    assert ratio_to_ideal(result) == pytest.approx(ratio_to_ideal(in_memory)) and ratio_to_ideal(result) > 0


def test_real_runs_go_through_launch_run_to_dir(lftrack_run: LftrackRun, paper: Scenario,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[dict[str, Any]] = []

    def fake_run_to_dir(scenario: Scenario, out: Path, *, duration: float | None = None) -> dict[str, Any]:
        calls.append({"scenario": scenario, "out": out, "duration": duration})
        return run_virtual_to_dir(scenario, out, duration=duration, faults=FaultModel.none(), progress=False)

    monkeypatch.setattr(launch, "run_to_dir", fake_run_to_dir)
    result = lftrack_run(paper, virtual=False, duration=1.0)
    assert calls[0]["scenario"] is paper and calls[0]["duration"] == 1.0 and result.path == calls[0]["out"]
    with pytest.raises(NotImplementedError, match="faults in real runs"):
        lftrack_run(paper, virtual=False, faults={"default": {"loss": 0.1}})
    monkeypatch.delattr(launch, "run_to_dir")
    with pytest.raises(NotImplementedError, match="run_to_dir"):
        lftrack_run(paper, virtual=False)
