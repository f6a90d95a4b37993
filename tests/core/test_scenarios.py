"""Scenario files: shipped ones load as the paper prints them; bad ones get errors naming file and key."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from lftrack import scenarios
from lftrack.scenarios import ScenarioError
from lftrack.transport.faults import Bernoulli, Constant, FaultModel, LinkFaults

PAPER_L = np.array([[2, -1, 0, 0, -1], [-1, 2, -1, 0, 0], [0, -1, 2, -1, 0], [0, 0, -1, 2, -1], [-1, 0, 0, -1, 2]])


def test_paper_scenarios_match_section_5() -> None:
    for name in ("paper-first-order", "paper-second-order"):
        s = scenarios.load(name)
        np.testing.assert_array_equal(s.graph.laplacian().toarray(), PAPER_L)
        np.testing.assert_array_equal(s.graph.b, [1, 0, 0, 0, 0])
        assert (s.params.l, s.params.c, s.params.tau, s.params.k1, s.params.d0) == (1.0, 0.5, 1.0, 1.0, 0.0)
        assert s.leader.x0.tolist() == [0.0] and s.x_init.ravel().tolist() == [3, 0, -2, 1, -1]
        assert s.leader.u0(2.5) == pytest.approx(np.sin(0.2 * np.pi * 2.5))
        assert s.duration == 60.0
    second = scenarios.load("paper-second-order")
    assert second.params.k2 == 2.0 and second.v_init.ravel().tolist() == [1, -2, 3, 0, -1]


def test_every_shipped_scenario_loads() -> None:
    assert {"paper-first-order", "paper-second-order", "simplified-first-order",
            "baseline-first-order"} <= set(scenarios.shipped())
    for name in scenarios.shipped():
        scenarios.load(name)


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


BASE = Path(scenarios.shipped()["paper-first-order"]).read_text()


@pytest.mark.parametrize(("edit", "key", "words"), [
    (("[params]", "[params]\ncolour = 3"), "params.colour", "unknown key"),
    (("leader_weights = [1, 0, 0, 0, 0]", "leader_weights = [1, 0, 0]"), "graph.leader_weights", "5 entries"),
    (("c = 0.5", "c = -0.5"), "params.c", "> 0"),
    (("x = [0, 3, 0, -2, 1, -1]", "x = [0, 3]"), "initial.x", "6 entries"),
    (("algorithm = \"first-order\"", "algorithm = \"fourth-order\""), "algorithm", "expected one of"),
    (("leader_weights = [1, 0, 0, 0, 0]", "leader_weights = [0, 0, 0, 0, 0]"), "graph", "not globally reachable"),
    (("kind = \"sine\"       # u0(t) = sin(0.2 pi t)", "kind = \"import os\""), "leader.input", "expected one of"),
    (("edges = [[1, 2], [2, 3], [3, 4], [4, 5], [5, 1]]", "edges = [[1, 2], [2, 9]]"), "graph.edges[1]", "1..5"),
    (("[initial]\nx = [0, 3, 0, -2, 1, -1]   # leader first", "[initial]"), "initial.x", "missing"),
])
def test_bad_scenarios_name_file_key_and_expectation(tmp_path: Path, edit: tuple[str, str], key: str,
                                                     words: str) -> None:
    assert edit[0] in BASE
    path = _write(tmp_path, BASE.replace(edit[0], edit[1]))
    with pytest.raises(ScenarioError) as info:
        scenarios.load(path)
    message = str(info.value)
    assert str(path) in message and info.value.key == key and words in message


def test_unreachable_followers_are_named(tmp_path: Path) -> None:
    text = BASE.replace("edges = [[1, 2], [2, 3], [3, 4], [4, 5], [5, 1]]", "edges = [[1, 2], [3, 4], [4, 5]]")
    with pytest.raises(ScenarioError, match="f3, f4, f5"):
        scenarios.load(_write(tmp_path, text))


def test_syntax_error_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="not valid TOML"):
        scenarios.load(_write(tmp_path, "name = [unclosed"))
    with pytest.raises(ScenarioError, match="shipped"):
        scenarios.load(tmp_path / "nope.toml")


def test_builders_and_vectors() -> None:
    data = tomllib.loads(BASE)
    data["graph"] = {"builder": "random", "followers": 50, "extra_edges": 20, "seed": 3, "leader_to": [1, 7]}
    data["dim"] = 2
    data["leader"]["input"] = [{"kind": "sine"}, {"kind": "constant", "value": 0.5}]
    data["initial"]["x"] = [[0.0, 0.0]] * 51
    s = scenarios.parse(data, "inline")
    assert s.graph.n == 50 and s.dim == 2 and s.graph.b[[0, 6]].tolist() == [1.0, 1.0]
    assert s.leader.u0(1.0)[1] == 0.5


def test_the_network_table_is_parsed_once_at_load() -> None:
    assert scenarios.load("paper-first-order").faults == FaultModel.none()
    data = tomllib.loads(BASE)
    data["network"] = {"seed": 3, "default": {"delay": 0.01, "loss": 0.1}}
    s = scenarios.parse(data, "inline")
    assert s.faults == FaultModel(default=LinkFaults(delay=Constant(0.01), loss=Bernoulli(0.1)), seed=3)
    assert scenarios.parse_network(scenarios.network_spec(s.faults), agents=s.agent_ids, source="x") == s.faults
    data["network"] = {"link": [{"src": "f9"}]}
    with pytest.raises(ScenarioError) as info:
        scenarios.parse(data, "inline")
    assert info.value.key == "network.link[0].src"
