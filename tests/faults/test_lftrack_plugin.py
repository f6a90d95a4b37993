"""The ``lftrack`` pytest plugin as a user meets it: the ``lftrack_run`` fixture and the helpers."""

from __future__ import annotations

import math

import numpy as np
import pytest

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


@pytest.mark.integration
def test_real_runs_apply_the_faults_in_the_agents(lftrack_run: LftrackRun, paper: Scenario) -> None:
    """``virtual=False`` with ``faults``: the agent processes' own fault layer drops 30% of every link."""
    result = lftrack_run(paper, virtual=False, duration=3.0, faults={"default": {"loss": 0.3}})
    assert result.path is not None and (result.path / "metrics.json").is_file()
    links = result.metrics["network"]["links"]
    assert set(links) == {f"{a}->{b}" for a in paper.agent_ids for b in paper.agent_ids
                          if b in _targets(paper, a)}
    sent = sum(link["sent"] for link in links.values())
    lost = sum(link["lost"] for link in links.values())
    assert sent > 500  # at any load the agents tick and publish
    assert abs(lost / sent - 0.3) < 4 * math.sqrt(0.21 / sent), (lost, sent)  # binomial, 4 sigma
    assert result.events("fault")  # every injected loss is an event in the agent's record


def _targets(sc: Scenario, agent: str) -> set[str]:
    g = sc.graph
    if agent == "leader":
        return {f for f, b in zip(g.ids, g.b, strict=True) if b > 0}
    return {g.ids[j] for j in g.neighbours(g.ids.index(agent))}
