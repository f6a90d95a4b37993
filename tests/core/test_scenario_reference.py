"""docs/scenarios.md is generated from the loader's own schema, and the loader reads exactly what the schema says."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

import pytest

from lftrack import scenarios
from lftrack.scenarios import _schema, loader, reference
from lftrack.scenarios._validate import Table, record_reads

DOC = Path(__file__).resolve().parents[2] / "docs" / "scenarios.md"

EVERYTHING: dict[str, Any] = {
    "name": "everything", "description": "every key the loader knows", "algorithm": "first-order", "duration": 5.0,
    "dim": 1,
    "graph": {"builder": "random", "followers": 4, "extra_edges": 1, "seed": 3, "leader_to": [1, 2]},
    "params": {"k1": 1.5, "k2": 2.5, "l": 1.2, "c": 0.4, "tau": [1, 1, 2, 2], "d0": 0.1,
               "remedy": {"kind": "leakage", "width": 0.0, "leak": 0.1}},
    "leader": {"input": {"kind": "sine"}},
    "initial": {"x": [0, 1, 2, 3, 4], "v": [0, 0, 0, 0, 0]},
    "simulation": {"dt": 0.002, "method": "euler", "record_dt": 0.02},
    "runtime": {"rate_hz": 50.0, "rates": {"f1": 100.0}, "jitter": 0.1, "speed": 2.0, "max_age": 0.5},
    "network": {"seed": 4,
                "default": {"delay": 0.01, "jitter": 0.001, "loss": {"kind": "bernoulli", "p": 0.1},
                            "duplicate": 0.01},
                "link": [{"src": "leader", "dst": "*", "delay": {"kind": "uniform", "low": 0, "high": 0.02},
                          "jitter": 0.0, "loss": 0.2, "duplicate": 0.0}],
                "partition": [{"start": 1.0, "end": 2.0, "links": [["f1", "f2"]], "directed": True},
                              {"start": 3.0, "end": 4.0, "groups": [["leader", "f1"], ["f2", "f3", "f4"]]}],
                "crash": [{"agent": "f3", "at": 1.0, "restart": 2.0, "resume": True}],
                "clock_offset": {"f2": 0.01}},
    "assumed": {"k1": "chosen"},
}
EDGES_AND_GRID = [
    {"followers": 3, "edges": [[1, 2], [2, 3, 2.0]], "leader_weights": [1, 0, 0]},
    {"builder": "grid", "rows": 2, "cols": 2, "leader_weights": [1, 0, 0, 1]},
]


def test_the_checked_in_reference_is_what_the_generator_writes() -> None:
    assert DOC.read_text(encoding="utf-8") == reference.render(), (
        "docs/scenarios.md is stale: run `python -m lftrack.scenarios.reference > docs/scenarios.md`")


def test_every_declared_key_is_read_by_the_loader(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(DOC.parents[1] / "examples"))  # pi_consensus: an algorithm with own parameters
    with record_reads() as read:
        scenarios.load(DOC.parents[1] / "examples" / "pi-consensus.toml")
        scenarios.parse(EVERYTHING, "everything")
        for graph in EDGES_AND_GRID:
            n = graph.get("followers", 4)
            scenarios.parse({**EVERYTHING, "graph": graph, "params": {},
                             "initial": {"x": list(range(n + 1)), "v": [0] * (n + 1)}, "network": {}}, "g")
        for path in scenarios.shipped().values():
            scenarios.load(path)
    declared = {k.path for k in _schema.KEYS}
    assert declared - read == set(), "declared but never read by the loader"
    assert read - declared == set()


@pytest.mark.parametrize("where", ["", "graph", "params", "params.remedy", "leader", "initial", "simulation",
                                   "runtime", "network", "network.default", "network.link.0", "network.partition.0",
                                   "network.crash.0"])
def test_a_key_the_schema_does_not_declare_is_refused(where: str) -> None:
    data = copy.deepcopy(EVERYTHING)
    table: Any = data
    for part in filter(None, where.split(".")):
        table = table[int(part)] if part.isdigit() else table[part]
    table["no_such_key"] = 1
    with pytest.raises(scenarios.ScenarioError, match="no_such_key: unknown key; allowed here"):
        scenarios.parse(data, "bad")


def test_defaults_are_the_declared_ones() -> None:
    minimal = {"algorithm": "second-order", "graph": {"builder": "ring", "followers": 3},
               "leader": {"input": {"kind": "constant"}}, "initial": {"x": [0, 1, 2, 3], "v": [0, 0, 0, 0]}}
    sc = scenarios.parse(minimal, "minimal.toml")

    def default(path: str) -> Any:
        return _schema.lookup(path).default  # type: ignore[union-attr]

    assert sc.name == "minimal" and sc.description == default("description")
    assert (sc.duration, sc.dim) == (default("duration"), default("dim"))
    assert (sc.simulation.dt, sc.simulation.method, sc.simulation.record_dt) == (
        default("simulation.dt"), default("simulation.method"), default("simulation.record_dt"))
    assert (sc.runtime.rate_hz, sc.runtime.jitter, sc.runtime.speed, sc.runtime.max_age) == (
        default("runtime.rate_hz"), default("runtime.jitter"), default("runtime.speed"), None)
    p = sc.params
    assert (p.k1, p.k2, p.l, p.c, p.tau, p.d0, p.remedy.kind) == tuple(
        default(f"params.{k}") for k in ("k1", "k2", "l", "c", "tau", "d0", "remedy.kind"))
    assert sc.graph.b.tolist() == [1.0, 0.0, 0.0] and sc.faults.is_none
    assert _schema.lookup("graph.builder").choices == loader.BUILDERS  # type: ignore[union-attr]


def test_the_example_in_the_reference_loads() -> None:
    sc = scenarios.parse(tomllib.loads(reference.EXAMPLE), "example.toml")
    assert sc.name == "my-ring" and sc.graph.n == 4 and not sc.faults.is_none


def test_reading_an_undeclared_key_or_another_default_is_a_bug_in_lftrack() -> None:
    with pytest.raises(_schema.SchemaError, match=r"runtime\.nope is not declared"):
        Table("f.toml", {}, "runtime").get("nope")
    with pytest.raises(_schema.SchemaError, match=r"declared 100\.0"):
        Table("f.toml", {}, "runtime").number("rate_hz", 50.0)
    assert Table("f.toml", {"kind": "x"}, "network.default.delay").string("kind") == "x"  # a law: not tracked
