"""A scenario written back as a table (what real agents load) parses into an equal scenario."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.core.params import Params


def _same(a: scenarios.Scenario, b: scenarios.Scenario) -> None:
    assert a.algorithm is b.algorithm and a.name == b.name and a.duration == b.duration
    assert a.params.to_dict() == b.params.to_dict()
    assert a.leader.profiles == b.leader.profiles and a.leader.order == b.leader.order
    np.testing.assert_array_equal(a.leader.x0, b.leader.x0)
    np.testing.assert_array_equal(a.x_init, b.x_init)
    if a.v_init is not None:
        np.testing.assert_array_equal(a.v_init, b.v_init)
        np.testing.assert_array_equal(a.leader.v0, b.leader.v0)
    assert (a.graph.A != b.graph.A).nnz == 0 and np.array_equal(a.graph.b, b.graph.b)
    assert a.runtime == b.runtime and a.simulation == b.simulation and a.faults == b.faults


@pytest.mark.parametrize("name", sorted(scenarios.shipped()))
def test_every_shipped_scenario_round_trips(name: str, tmp_path: Path) -> None:
    sc = scenarios.load(name)
    path = tmp_path / "scenario.json"
    path.write_text(json.dumps(scenarios.scenario_spec(sc)))
    _same(sc, scenarios.load(path))


def test_a_scenario_changed_in_python_round_trips(tmp_path: Path) -> None:
    sc = scenarios.load("paper-second-order")
    changed = dataclasses.replace(sc, params=Params(k1=2.5, k2=3.0, tau=[1.0, 2.0, 3.0, 4.0, 5.0], d0=0.1),
                                  duration=12.0, runtime=dataclasses.replace(sc.runtime, rate_hz=50.0, max_age=0.3))
    path = tmp_path / "scenario.json"
    path.write_text(json.dumps(scenarios.scenario_spec(changed)))
    _same(changed, scenarios.load(path))


def test_a_broken_json_scenario_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    path.write_text("{not json")
    with pytest.raises(scenarios.ScenarioError, match=r"bad\.json: <syntax>: not valid JSON"):
        scenarios.load(path)
