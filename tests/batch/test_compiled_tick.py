"""The batched engine's compiled tick (the plug-ins' algebra traced into one numba function) against its numpy
tick (the plug-ins' functions on arrays): equal values, counts and divergences, on every code path."""

from __future__ import annotations

import dataclasses
import re
import sys
import threading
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


def _same(got: float, want: float) -> bool:
    return bool(np.array_equal(got, want, equal_nan=True) and np.signbit(got) == np.signbit(want))


def test_the_compiled_helpers_round_as_numpy_does_on_arrays() -> None:
    # signed zeros included: numpy's minimum / maximum give the second operand on a tie, its clip with number
    # bounds keeps x (with array bounds it is maximum then minimum)
    program = _compiled.trace_tick(EVERY_OP, with_algorithm(scenarios.load("paper-first-order"), EVERY_OP).params,
                                   implicit=False, n=5)
    _compiled.load(program)
    m = sys.modules[program.name]
    edge = [0.0, -0.0, 1.5, -2.5, np.inf, -np.inf, np.nan, 1e-300, -1e308, 1.0, -1.0]
    for n in (1, 64):
        for x in edge:
            xs = np.full(n, x)
            assert _same(m._sign(x), np.sign(xs)[-1]), x
            for y in edge:
                ys = np.full(n, y)
                assert _same(m._min(x, y), np.minimum(xs, ys)[-1]), (x, y)
                assert _same(m._max(x, y), np.maximum(xs, ys)[-1]), (x, y)
                for z in (0.0, -0.0, 1.0, np.nan):
                    assert _same(m._clip(x, y, z), np.clip(xs, y, z)[-1]), (x, y, z)
                    assert _same(m._min(m._max(x, y), z), np.clip(xs, ys, np.full(n, z))[-1]), (x, y, z)


def _consensus_with(name: str, extra: Callable[[Any, Any, Any], Any], **fields: Any) -> Scenario:
    """The consensus baseline with ``0.01 * extra(s, b, p)`` added to u (and more ``rhs`` outputs: ``fields``)."""
    def rhs(s: Any, obs: Any, nbr: Any, leader: Any, b: Any, p: Any) -> tuple:
        u = -p.k1 * (nbr["x"] + b * (s["x"] - leader["x0"])) + 0.01 * extra(s, b, p)
        return {"x": u, **fields}, u

    sc = scenarios.load("baseline-first-order")
    algorithm = dataclasses.replace(sc.algorithm, name=name, rhs=rhs, observer_states=tuple(fields),
                                    recorded=("x", "u", *fields))
    return dataclasses.replace(sc, algorithm=algorithm)


@pytest.mark.parametrize("case", ["max of -0", "min of -0", "clip of -0 (number bounds)", "clip (array bounds)",
                                  "plain-number derivatives", "a branch on a gain"])
def test_plug_ins_at_the_edges_of_numpy_s_rules_run_compiled_with_its_values(case: str) -> None:
    cases = {  # found in review: each differed before the fix
        "max of -0": lambda s, b, p: np.clip(1.0 / np.maximum(-b * p.k1, 0.0), -1.0, 1.0),
        "min of -0": lambda s, b, p: np.clip(1.0 / np.minimum(b * p.k1, 0.0), -1.0, 1.0),
        "clip of -0 (number bounds)": lambda s, b, p: np.clip(1.0 / np.clip(-b * p.k1, 0.0, 1.0), -1.0, 1.0),
        "clip (array bounds)": lambda s, b, p: np.clip(1.0 / np.clip(-b * p.k1, 0.0 * b, b + 1.0), -1.0, 1.0),
        "plain-number derivatives": lambda s, b, p: s["c"] - s["a"],
        "a branch on a gain": lambda s, b, p: s["x"] if p.k1 > 1 else -s["x"],
    }
    fields = {"a": 0.5, "c": 1.5, "e": 2.5, "g": 3.5} if case == "plain-number derivatives" else {}
    sc = _consensus_with("edge", cases[case], **fields)
    assert why_not_compiled(sc) == ""
    grid = merge_run(sc, {}, 1.0)["t"]
    compiled = simulate_batch(sc, [FaultModel()], [0], duration=1.0, grid=grid, compiled=True)
    _assert_same_runs(compiled, simulate_batch(sc, [FaultModel()], [0], duration=1.0, grid=grid, compiled=False))
    if fields:
        assert [float(compiled.followers[q][-1, 0, 0, 0]) for q in fields] == pytest.approx([0.5, 1.5, 2.5, 3.5])


@pytest.mark.parametrize(("extra", "why"), [
    (lambda s, b, p: (s["x"] > 0) + (b >= 0), r"arithmetic \(\+\) on a traced boolean"),
    (lambda s, b, p: -(s["x"] > 0), r"arithmetic \(neg\) on a traced boolean"),
    (lambda s, b, p: np.logical_and(b, s["x"]), "of a traced number"),
    (lambda s, b, p: np.where(s["x"], 1.0, 0.0), "not a traced boolean"),
], ids=["bool + bool", "-bool", "logical_and of numbers", "where on a number"])
def test_numpy_s_boolean_rules_are_not_traced_but_named(extra: Callable[[Any, Any, Any], Any], why: str) -> None:
    sc = _consensus_with("booleans", extra)
    assert re.search(why, why_not_compiled(sc)), why_not_compiled(sc)


def test_the_numpy_tick_stops_a_follower_whose_own_u_overflows() -> None:
    # Found in review: the numpy tick first tested u.sum() over the whole batch, where huge values of opposite
    # signs cancel. Each follower is checked on its own now, as an agent checks its u.
    def observe(s: Any, leader: Any, b: Any, p: Any) -> dict:
        return {"x": s["x"]}

    def rhs(s: Any, obs: Any, nbr: Any, leader: Any, b: Any, p: Any) -> tuple:
        return {"x": p.k1 * s["x"]}, p.k1 * s["x"]

    huge = Algorithm("huge", 1, leader_fields=("x0",), shared=("x",), observer_states=(), observe=observe, rhs=rhs,
                     recorded=("x", "u"))
    base = _scenario("plane-random-20", {"plausible": np.inf}, {"k1": 1e308})
    x = np.zeros((20, 2))
    for q in range(4):  # followers q, q + 4, ... cancel in numpy's pairwise sum over the batch
        for m, sign in enumerate((1, -1, 1, -1, 0)):
            x[q + 4 * m] = sign
    sc = dataclasses.replace(base, algorithm=huge, x_init=x)
    grid = merge_run(sc, {}, 0.1)["t"]
    runs = {c: simulate_batch(sc, [FaultModel()], [0], duration=0.1, grid=grid, compiled=c) for c in (True, False)}
    assert (runs[False].died[0, :16] == 0).all()  # u = [+-1e308, +-1e308]: its own sum overflows at tick 0
    _assert_same_runs(runs[True], runs[False])


def test_an_observation_of_one_component_is_sent_and_recorded_in_every_component() -> None:
    # Found in review: in 2-D an observation that depends on b only has shape (B, N, 1) in numpy; the numpy tick
    # sent and recorded one component of it (and read past the array for the second)
    def observe(s: Any, leader: Any, b: Any, p: Any) -> dict:
        return {"x": s["x"], "flag": b * 2.0}

    def rhs(s: Any, obs: Any, nbr: Any, leader: Any, b: Any, p: Any) -> tuple:
        u = -p.k1 * (nbr["x"] + b * (s["x"] - leader["x0"])) + 0.01 * nbr["flag"]
        return {"x": u}, u

    narrow = Algorithm("narrow", 1, leader_fields=("x0",), shared=("x", "flag"), observer_states=(),
                       observe=observe, rhs=rhs, recorded=("x", "u", "flag"))
    sc = dataclasses.replace(_scenario("plane-random-20", {}, {}), algorithm=narrow)
    grid = merge_run(sc, {}, 1.0)["t"]
    runs = {c: simulate_batch(sc, [FaultModel()], [0], duration=1.0, grid=grid, compiled=c) for c in (True, False)}
    flag = runs[False].followers["flag"][-1, 0]
    assert np.array_equal(flag[:, 0], flag[:, 1]) and set(flag.ravel()) <= {0.0, 2.0}
    _assert_same_runs(runs[True], runs[False])


def test_a_tick_that_cannot_be_loaded_runs_in_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    def unwritable(program: _compiled.TickProgram) -> Any:
        raise OSError("no writable directory for the compiled tick (a test)")

    monkeypatch.setattr(_compiled, "load", unwritable)
    sc = _scenario("baseline-first-order", {}, {})
    assert "no writable directory" in why_not_compiled(sc)
    runs = simulate_batch(sc, [FaultModel()], [0], duration=0.5, grid=merge_run(sc, {}, 0.5)["t"])
    assert not runs.compiled and np.isfinite(runs.followers["x"]).all()


def test_threads_loading_one_tick_at_once_get_the_same_module(tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LFTRACK_KERNEL_DIR", str(tmp_path / "kernels"))
    sc = scenarios.load("paper-second-order")
    program = _compiled.trace_tick(sc.algorithm, sc.params, implicit=True, n=sc.graph.n)
    _compiled._LOADED.pop(program.name, None)
    barrier, got = threading.Barrier(6), []

    def load() -> None:
        barrier.wait()
        got.append(_compiled.load(program))

    threads = [threading.Thread(target=load) for _ in range(6)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(got) == 6 and all(run is got[0] for run in got)
    assert (tmp_path / "kernels" / f"{program.name}.py").read_text() == program.source


def test_a_shared_kernel_directory_someone_else_may_write_in_is_refused(tmp_path: Path) -> None:
    folder = tmp_path / "shared"
    folder.mkdir(mode=0o777)
    folder.chmod(0o777)
    with pytest.raises(OSError, match="not this user's own"):
        _compiled._private(folder)
    assert _compiled._private(tmp_path / "mine") == tmp_path / "mine"


def _branchy(s: Any, obs: Any, nbr: Any, leader: Any, b: Any, p: Any) -> tuple:
    u = -p.k1 * (nbr["x"] + b * (s["x"] - leader["x0"]))
    if (np.abs(u) > 1).any():  # a branch on values: not traceable
        u = np.clip(u, -1.0, 1.0)
    return {"x": u}, u


def test_a_plug_in_the_tracer_cannot_follow_runs_its_numpy_tick() -> None:
    consensus = scenarios.load("baseline-first-order")
    branchy = dataclasses.replace(consensus.algorithm, name="branchy", rhs=_branchy)
    sc = dataclasses.replace(consensus, algorithm=branchy)
    assert why_not_compiled(sc) == "algorithm branchy: .any of a traced value (array methods and reductions are not " \
                                   "traced)"
    grid = merge_run(sc, {}, 1.0)["t"]
    runs = simulate_batch(sc, [FaultModel()], [0], duration=1.0, grid=grid)
    assert not runs.compiled and np.isfinite(runs.followers["x"]).all()
    with pytest.raises(ValueError, match=r"cannot be compiled.*\.any of a traced value"):
        simulate_batch(sc, [FaultModel()], [0], duration=1.0, grid=grid, compiled=True)


def test_the_cli_says_which_tick_runs_in_numpy_and_why(capsys: pytest.CaptureFixture[str]) -> None:
    from lftrack.agents.cli import _compile_notice

    consensus = scenarios.load("baseline-first-order")
    branchy = dataclasses.replace(consensus, algorithm=dataclasses.replace(consensus.algorithm, name="branchy",
                                                                           rhs=_branchy))
    _compile_notice("sweep", [consensus, branchy])
    err = capsys.readouterr().err
    assert "algorithm branchy: .any of a traced value (array methods and reductions are not traced): its tick " \
           "runs in numpy" in err
    assert "consensus-first-order:" not in err


@pytest.mark.parametrize(("expression", "what"), [
    (lambda x: x**3, "power 3"),
    (lambda x: 1.0 if x > 0 else 0.0, r"a branch \(if / and / or\) on a traced value"),
    (lambda x: x[0], "indexing"),
    (lambda x: np.exp(x), "numpy.exp"),
    (lambda x: x.sum(), r"\.sum of a traced value"),
    (lambda x: float(x), "float"),
    (lambda x: np.array([1.0]) * x, "ndarray"),
])
def test_what_the_tracer_cannot_follow_is_refused_by_name(expression: Callable[[Sym], Any], what: str) -> None:
    with pytest.raises(NotTraceable, match=what):
        expression(Sym("leaf", ("x",)))


def test_generated_modules_go_where_lftrack_kernel_dir_says(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LFTRACK_KERNEL_DIR", str(tmp_path / "kernels"))
    program = _compiled.trace_tick(EVERY_OP, with_algorithm(scenarios.load("paper-first-order"), EVERY_OP).params,
                                   implicit=True, n=5)
    _compiled._LOADED.pop(program.name, None)
    _compiled.load(program)
    assert (tmp_path / "kernels" / f"{program.name}.py").read_text() == program.source
