"""Algorithms as plug-ins: the registry (built-ins, entry points, ``module:ATTR``), declarations, per-neighbour
views, and a scenario that names a third-party algorithm and its own parameters."""

from __future__ import annotations

import dataclasses
from importlib.metadata import EntryPoint
from pathlib import Path

import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.core import algorithms
from lftrack.agents.core.algorithm import Algorithm, AlgorithmError
from lftrack.agents.core.algorithms import ALGORITHMS, get_algorithm, reference_of
from lftrack.agents.core.algorithms.consensus import CONSENSUS_FIRST_ORDER
from lftrack.agents.core.algorithms.consensus import observe as plant_observe
from lftrack.agents.runtime.virtual import simulate_virtual
from lftrack.agents.simulate import ideal_run

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _rhs_from_view(s, obs, nbr, leader, b, p, *, view):  # type: ignore[no-untyped-def]
    """The consensus baseline written against the per-neighbour view instead of the summed terms."""
    e = np.zeros_like(s["x"])
    for sender, entry in view.items():
        e += entry.weight * (s["x"] - (entry.values["x0"] if sender == "leader" else entry.values["x"]))
    u = -p.k1 * e
    return {"x": u}, u


VIEW_CONSENSUS = Algorithm("view-consensus", 1, leader_fields=("x0",), shared=("x",), observer_states=(),
                           observe=plant_observe, rhs=_rhs_from_view, neighbour_view=True)


def test_the_builtins_are_found_in_their_modules() -> None:
    assert sorted(ALGORITHMS) == ["consensus-first-order", "consensus-second-order", "first-order",
                                  "first-order-simplified", "leader-relay", "leader-relay-second-order",
                                  "second-order"]
    assert all(reference_of(a) == name for name, a in ALGORITHMS.items())


def test_unknown_names_list_the_choices() -> None:
    with pytest.raises(AlgorithmError, match=r"expected one of .*first-order.*'package\.module:NAME'"):
        get_algorithm("fourth-order")


def test_a_module_reference_is_imported(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(EXAMPLES))
    alg = get_algorithm("pi_consensus:PI_CONSENSUS")
    assert alg.name == "pi-consensus" and reference_of(alg) == "pi_consensus:PI_CONSENSUS"
    assert reference_of(VIEW_CONSENSUS) == f"{__name__}:VIEW_CONSENSUS"


@pytest.mark.parametrize(("ref", "words"), [
    ("no_such_module_xyz:ALG", "cannot import module 'no_such_module_xyz'"),
    ("numpy:pi", "is float, not an lftrack Algorithm"),
    ("numpy:", "expected 'package.module:NAME'"),
])
def test_bad_references_say_what_is_wrong(ref: str, words: str) -> None:
    with pytest.raises(AlgorithmError, match=words):
        get_algorithm(ref)


def test_an_entry_point_names_an_algorithm(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(EXAMPLES))
    eps = [EntryPoint(name="pi", value="pi_consensus:PI_CONSENSUS", group=algorithms.ENTRY_POINT_GROUP)]
    monkeypatch.setattr(algorithms, "entry_points", lambda group: eps if group == algorithms.ENTRY_POINT_GROUP else [])
    assert get_algorithm("pi").name == "pi-consensus"
    assert "pi" in algorithms.available()


@pytest.mark.parametrize(("kwargs", "words"), [
    ({"order": 3}, "order must be 1 or 2"),
    ({"leader_fields": ("x9",)}, "not leader signals"),
    ({"shared": (), "leader_fields": ()}, "exchanges nothing"),
    ({"parameters": {"k1": 1.0}}, "clash with the common gains"),
])
def test_inconsistent_declarations_are_refused(kwargs: dict, words: str) -> None:
    with pytest.raises(AlgorithmError, match=words):
        dataclasses.replace(CONSENSUS_FIRST_ORDER, **kwargs)


def test_a_scenario_names_a_plugin_and_sets_its_parameters(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.syspath_prepend(str(EXAMPLES))
    sc = scenarios.load(EXAMPLES / "pi-consensus.toml")
    assert sc.algorithm.name == "pi-consensus" and sc.params.extra == {"ki": 0.5}
    text = (EXAMPLES / "pi-consensus.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("ki = 0.5", "kj = 0.5"))
    with pytest.raises(scenarios.ScenarioError, match=r"params\.kj: unknown key; allowed here: .*'ki'"):
        scenarios.load(bad)


def _with(sc: scenarios.Scenario, alg: Algorithm) -> scenarios.Scenario:
    return dataclasses.replace(sc, algorithm=alg, duration=10.0)


def test_a_view_algorithm_equals_the_summed_one_on_the_ideal_graph_and_over_agents() -> None:
    base = scenarios.load("baseline-first-order")
    summed, viewed = _with(base, CONSENSUS_FIRST_ORDER), _with(base, VIEW_CONSENSUS)
    ts_s, _ = ideal_run(summed, dt=0.01, method="rk4")
    ts_v, _ = ideal_run(viewed, dt=0.01, method="rk4")
    np.testing.assert_allclose(ts_v["x"], ts_s["x"], rtol=0, atol=1e-12)
    rec_s = simulate_virtual(summed, progress=False).records
    rec_v = simulate_virtual(viewed, progress=False).records
    xs = [[r["v"]["x"] for r in rec_s[f] if r["k"] == "tick"] for f in base.graph.ids]
    xv = [[r["v"]["x"] for r in rec_v[f] if r["k"] == "tick"] for f in base.graph.ids]
    np.testing.assert_allclose(np.array(xv), np.array(xs), rtol=0, atol=1e-12)


def test_the_view_carries_stamps_and_ages() -> None:
    seen: list[dict] = []

    def spy(s, obs, nbr, leader, b, p, *, view):  # type: ignore[no-untyped-def]
        seen.append({k: (e.age, e.weight) for k, e in view.items()})
        return _rhs_from_view(s, obs, nbr, leader, b, p, view=view)

    sc = _with(scenarios.load("baseline-first-order"), dataclasses.replace(VIEW_CONSENSUS, rhs=spy))
    sc = dataclasses.replace(sc, duration=0.5)
    simulate_virtual(sc, progress=False)
    late = [v for v in seen if "leader" in v]
    assert late and all(age >= 0 for v in seen for age, _ in v.values())
    assert all(v["leader"][1] == 1.0 for v in late)  # b_1 of the paper graph
    assert max(age for v in seen for age, _ in v.values()) > 0  # one tick old: message passing costs a tick


def test_a_leader_input_plugin_is_named_like_an_algorithm(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.syspath_prepend(str(EXAMPLES))
    text = (EXAMPLES / "pi-consensus.toml").read_text()
    path = tmp_path / "triangle.toml"
    path.write_text(text.replace('kind = "constant"\nvalue = 0.5',
                                 'kind = "pi_consensus:Triangle"\namplitude = 2.0\nperiod = 8.0'))
    sc = scenarios.load(path)
    (profile,) = sc.leader.profiles
    assert type(profile).__name__ == "Triangle" and profile.amplitude == 2.0
    assert sc.leader.u0(2.0)[0] == pytest.approx(0.0) and sc.leader.u0(4.0)[0] == pytest.approx(-2.0)
    spec = scenarios.scenario_spec(sc)
    assert spec["leader"]["input"] == {"kind": "pi_consensus:Triangle", "amplitude": 2.0, "period": 8.0}
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('kind = "constant"', 'kind = "numpy:pi"'))
    with pytest.raises(scenarios.ScenarioError, match=r"leader\.input.*numpy:pi is not a Profile dataclass"):
        scenarios.load(bad)


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_every_builtin_pickles_for_sweep_workers(name: str) -> None:
    import pickle

    assert pickle.loads(pickle.dumps(ALGORITHMS[name])) == ALGORITHMS[name]
