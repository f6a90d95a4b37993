"""The batched engine's compiled tick (the plug-ins' algebra traced into one numba function) against its numpy
tick (the plug-ins' functions on arrays): equal values, counts and divergences, on every code path."""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.batch import _compiled, _kernels, simulate_batch
from lftrack.agents.batch._trace import NotTraceable, Sym
from lftrack.agents.batch.engine import BatchRuns, why_not_compiled
from lftrack.agents.core.algorithm import Algorithm
from lftrack.agents.core.params import Remedy
from lftrack.agents.runtime.results import merge_run
from lftrack.scenarios import Scenario
from lftrack.transport.faults import (
    Bernoulli,
    Constant,
    FaultModel,
    GilbertElliott,
    LinkFaults,
    LinkRule,
    Normal,
    Partition,
    Uniform,
)

pytestmark = [pytest.mark.timeout(600),
              pytest.mark.skipif(bool(_kernels.UNCOMPILED), reason="numba is not importable: nothing is compiled")]

RANDOM = LinkFaults(delay=Uniform(0.0, 0.06), loss=Bernoulli(0.2), duplicate=0.3)
BURSTS = LinkFaults(delay=Normal(0.02, 0.01), jitter=0.005, loss=GilbertElliott(0.05, 0.3, 0.01, 0.8))
CUT = (Partition(1.0, 2.0, links=(("leader", "f1"), ("f2", "f3"))),)

CASES = {  # scenario, runtime, params, fault models (one run each)
    "first order: random delays, loss, duplicates": ("paper-first-order", {}, {}, [RANDOM, LinkFaults()]),
    "first order, implicit: bursts, jitter": ("paper-first-order", {"discretization": "implicit"}, {}, [BURSTS]),
    "first order: dead zone, a tau per follower": (
        "paper-first-order", {}, {"remedy": Remedy("dead_zone", width=0.02), "tau": [0.5, 1.0, 1.5, 2.0, 2.5]},
        [RANDOM]),
    "first order: leakage": ("paper-first-order", {}, {"remedy": Remedy("leakage", leak=0.1)}, [BURSTS]),
    "first order, implicit: boundary layer": (
        "paper-first-order", {"discretization": "implicit"}, {"remedy": Remedy("boundary_layer", width=0.05)},
        [RANDOM]),
    "second order, implicit: partition, max_age": (
        "paper-second-order", {"discretization": "implicit", "max_age": 0.3}, {},
        [FaultModel(default=LinkFaults(delay=Constant(0.01)), partitions=CUT)]),
    "second order: slow leader links, duplicates": (
        "paper-second-order", {}, {},
        [FaultModel(default=LinkFaults(delay=Constant(0.03), duplicate=0.5),
                    links=(LinkRule(src="leader", delay=Constant(0.1)),))]),
    "simplified: partition, max_age": (
        "simplified-first-order", {"max_age": 0.2}, {}, [FaultModel(default=RANDOM, partitions=CUT)]),
    "baseline: diverging": ("baseline-first-order", {"rate_hz": 100.0, "plausible": np.inf}, {"k1": 1000.0},
                            [LinkFaults(delay=Constant(0.05)), LinkFaults()]),
    "plane, 20 followers in 2-D": ("plane-random-20", {}, {}, [RANDOM, BURSTS]),
}


def _scenario(name: str, runtime: dict, params: dict) -> Scenario:
    sc = scenarios.load(name)
    if "tau" in params:
        params = {**params, "tau": np.array(params["tau"])}
    return dataclasses.replace(sc, runtime=dataclasses.replace(sc.runtime, rates={}, jitter=0.0, **runtime),
                               params=dataclasses.replace(sc.params, **params), faults=FaultModel.none())


def _models(faults: list) -> list[FaultModel]:
    return [f if isinstance(f, FaultModel) else FaultModel(default=f) for f in faults]


def _assert_same_runs(a: BatchRuns, b: BatchRuns) -> None:
    assert a.followers.keys() == b.followers.keys()
    for key in a.followers:
        assert np.array_equal(a.followers[key], b.followers[key], equal_nan=True), key
    for kind in a.boxes:
        assert np.array_equal(a.boxes[kind].counts, b.boxes[kind].counts), kind
        assert np.array_equal(a.ages[kind], b.ages[kind]), kind
    assert {k: v.tolist() for k, v in a.faults.items()} == {k: v.tolist() for k, v in b.faults.items()}
    assert np.array_equal(a.died, b.died) and np.array_equal(a.sent, b.sent)


@pytest.mark.parametrize("case", list(CASES))
def test_the_compiled_tick_equals_the_numpy_tick(case: str) -> None:
    name, runtime, params, faults = CASES[case]
    sc = _scenario(name, runtime, params)
    assert why_not_compiled(sc) == ""
    duration = 3.0
    grid = merge_run(sc, {}, duration)["t"]
    models = _models(faults)
    seeds = list(range(len(models)))
    compiled = simulate_batch(sc, models, seeds, duration=duration, grid=grid, compiled=True)
    numpy = simulate_batch(sc, models, seeds, duration=duration, grid=grid, compiled=False)
    assert compiled.compiled and not numpy.compiled
    _assert_same_runs(compiled, numpy)
    assert compiled.boxes["followers"].counts[0].sum() > 0
    if "diverging" in case:
        assert (compiled.died < compiled.t.size).all()  # every follower of both runs diverged


# A plug-in that uses every traced operation, with a gain of its own.
def _observe(s: Any, leader: Any, b: Any, p: Any) -> dict:
    return {"x": s["x"], "q": s["w"] / (1.0 + np.abs(s["x"] - leader["x0"])), "r": np.sqrt(s["w"] ** 2 + 1.0)}


def _rhs(s: Any, obs: Any, nbr: Any, leader: Any, b: Any, p: Any) -> tuple:
    e = nbr["x"] + b * (s["x"] - leader["x0"])
    far = (np.abs(e) > p.extra["gap"]) & ~(b == 0) | (s["w"] < -1.0)
    gain = np.where(far, p.k1, 0.5 * p.k1)
    u = -gain * np.clip(e, -2.0, 2.0) + np.minimum(np.maximum(obs["q"], -1.0), 1.0) - 0.1 * np.sign(s["w"])
    return {"x": u, "w": -(nbr["q"] + nbr["r"]) - abs(s["w"]) / obs["r"] + 1 / (1.0 + e**2)}, u


EVERY_OP = Algorithm("every-op", 1, leader_fields=("x0",), shared=("x", "q", "r"), observer_states=("w",),
                     observe=_observe, rhs=_rhs, parameters={"gap": 0.3}, recorded=("x", "u", "w", "q", "r"))


def with_algorithm(sc: Scenario, algorithm: Algorithm) -> Scenario:
    return dataclasses.replace(sc, algorithm=algorithm,
                               params=dataclasses.replace(sc.params, extra=dict(algorithm.parameters)))


def test_a_plug_in_using_every_traced_operation_runs_compiled_with_its_numpy_values() -> None:
    sc = with_algorithm(scenarios.load("paper-first-order"), EVERY_OP)
    assert why_not_compiled(sc) == ""
    grid = merge_run(sc, {}, 3.0)["t"]
    models = _models([RANDOM, LinkFaults()])
    compiled = simulate_batch(sc, models, [0, 1], duration=3.0, grid=grid, compiled=True)
    numpy = simulate_batch(sc, models, [0, 1], duration=3.0, grid=grid, compiled=False)
    _assert_same_runs(compiled, numpy)
    # another value of the gains reuses the compiled code: only the inputs change
    other = dataclasses.replace(sc, params=dataclasses.replace(sc.params, k1=2.0, extra={"gap": 0.1}))
    one, two = (_compiled.trace_tick(s.algorithm, s.params, implicit=False, n=5) for s in (sc, other))
    assert one.name == two.name and one.scalars.tolist() != two.scalars.tolist()


def test_the_compiled_helpers_round_as_numpy_does() -> None:
    program = _compiled.trace_tick(EVERY_OP, with_algorithm(scenarios.load("paper-first-order"), EVERY_OP).params,
                                   implicit=False, n=5)
    _compiled.load(program)
    module = sys.modules[program.name]
    edge = [0.0, -0.0, 1.5, -2.5, np.inf, -np.inf, np.nan, 1e-300, -1e308]
    for x in edge:
        for got, want in ((module._sign(x), np.sign(x)), (module._clip(x, -1.0, 1.0), np.clip(x, -1.0, 1.0))):
            assert np.array_equal(got, want, equal_nan=True) and np.signbit(got) == np.signbit(want), x
        for y in edge:
            for got, want in ((module._min(x, y), np.minimum(x, y)), (module._max(x, y), np.maximum(x, y))):
                assert np.array_equal(got, want, equal_nan=True), (x, y)


def _branchy(s: Any, obs: Any, nbr: Any, leader: Any, b: Any, p: Any) -> tuple:
    u = -p.k1 * (nbr["x"] + b * (s["x"] - leader["x0"]))
    if (np.abs(u) > 1).any():  # a branch on values: not traceable
        u = np.clip(u, -1.0, 1.0)
    return {"x": u}, u


def test_a_plug_in_the_tracer_cannot_follow_runs_its_numpy_tick() -> None:
    consensus = scenarios.load("baseline-first-order")
    branchy = dataclasses.replace(consensus.algorithm, name="branchy", rhs=_branchy)
    sc = dataclasses.replace(consensus, algorithm=branchy)
    assert "branch" in why_not_compiled(sc)
    grid = merge_run(sc, {}, 1.0)["t"]
    runs = simulate_batch(sc, [FaultModel()], [0], duration=1.0, grid=grid)
    assert not runs.compiled and np.isfinite(runs.followers["x"]).all()
    with pytest.raises(ValueError, match=r"cannot be compiled.*branch"):
        simulate_batch(sc, [FaultModel()], [0], duration=1.0, grid=grid, compiled=True)


@pytest.mark.parametrize(("expression", "what"), [
    (lambda x: x**3, "power 3"),
    (lambda x: x[0], "indexing"),
    (lambda x: np.exp(x), "numpy.exp"),
    (lambda x: x.sum(), "sum"),
    (lambda x: float(x), "float"),
    (lambda x: np.array([1.0]) * x, "ndarray"),
])
def test_what_the_tracer_cannot_follow_is_refused_by_name(expression: Callable[[Sym], Any], what: str) -> None:
    with pytest.raises((NotTraceable, AttributeError), match=what):
        expression(Sym("leaf", ("x",)))


def test_generated_modules_go_where_lftrack_kernel_dir_says(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LFTRACK_KERNEL_DIR", str(tmp_path / "kernels"))
    program = _compiled.trace_tick(EVERY_OP, with_algorithm(scenarios.load("paper-first-order"), EVERY_OP).params,
                                   implicit=True, n=5)
    _compiled._LOADED.pop(program.name, None)
    _compiled.load(program)
    assert (tmp_path / "kernels" / f"{program.name}.py").read_text() == program.source
