"""``[runtime] discretization``: validated, explicit by default, carried to every agent and to the same-tick
Euler reference, round-tripped by scenario_spec; RK4 ideal runs stay as printed."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.core.algorithms import ALGORITHMS
from lftrack.agents.core.params import Params
from lftrack.agents.runtime.agent import FollowerCore, cores_for
from lftrack.agents.simulate import ideal_run


def _with_runtime_line(tmp_path: Path, line: str) -> Path:
    text = Path(scenarios.shipped()["paper-first-order"]).read_text()
    text = "\n".join(row for row in text.splitlines() if not row.startswith("discretization"))
    (tmp_path / "s.toml").write_text(text.replace("[runtime]", f"[runtime]\n{line}"))
    return tmp_path / "s.toml"


def test_default_is_explicit_and_bad_values_are_refused(tmp_path: Path) -> None:
    assert scenarios.RuntimeSettings().discretization == "explicit"
    assert scenarios.load(_with_runtime_line(tmp_path, "")).runtime.discretization == "explicit"
    assert scenarios.load(_with_runtime_line(tmp_path, 'discretization = "implicit"')).runtime.discretization == \
        "implicit"
    with pytest.raises(scenarios.ScenarioError) as info:
        scenarios.load(_with_runtime_line(tmp_path, 'discretization = "trapezoidal"'))
    assert info.value.key == "runtime.discretization" and "implicit" in str(info.value)


def test_every_follower_gets_it_and_the_spec_round_trips() -> None:
    sc = scenarios.load("paper-second-order")
    sc = dataclasses.replace(sc, runtime=dataclasses.replace(sc.runtime, discretization="explicit"))
    cores = cores_for(sc, "r")
    assert {c.discretization for a, c in cores.items() if a != "leader"} == {"explicit"}  # type: ignore[union-attr]
    assert scenarios.parse(scenarios.scenario_spec(sc)).runtime == sc.runtime
    with pytest.raises(ValueError, match="discretization must be one of"):
        FollowerCore("r", "f1", ALGORITHMS["first-order"], Params(), 1.0, {}, np.zeros(1), None,
                     discretization="semi")


def test_the_same_tick_euler_reference_follows_the_agents_rk4_does_not() -> None:
    sc = scenarios.load("paper-first-order")
    runs = {}
    for disc in ("explicit", "implicit"):
        s = dataclasses.replace(sc, runtime=dataclasses.replace(sc.runtime, discretization=disc))
        runs[disc] = ideal_run(s, dt=0.01, method="euler", duration=5.0)[0]
        runs[f"rk4-{disc}"] = ideal_run(s, dt=0.01, method="rk4", duration=5.0)[0]
    assert not np.allclose(runs["explicit"]["d"], runs["implicit"]["d"])
    np.testing.assert_array_equal(runs["rk4-explicit"]["d"], runs["rk4-implicit"]["d"])
