"""A follower's tick is the reference simulator's Euler step: same state, same neighbour values -> the same
next state (to 1e-12), for every built-in algorithm, on a graph with several leader links and tau_i, with the
sgn terms explicit (as printed) and implicit (lftrack.agents.core.discrete)."""

from __future__ import annotations

import numpy as np
import pytest

from lftrack.agents.core import graph as graphs
from lftrack.agents.core.algorithms import ALGORITHMS
from lftrack.agents.core.discrete import DISCRETIZATIONS
from lftrack.agents.core.leader import LeaderModel
from lftrack.agents.core.params import Params
from lftrack.agents.core.profiles import Sine
from lftrack.agents.core.reference import Problem, derivatives, euler_step, laplacian_operator, refresh_all
from lftrack.agents.runtime.agent import FollowerCore
from lftrack.transport.wire import Message

RUN = "step"
DT = 1e-3


@pytest.mark.parametrize("discretization", DISCRETIZATIONS)
@pytest.mark.parametrize("name", sorted(ALGORITHMS))
@pytest.mark.parametrize("dim", [1, 2])
def test_follower_tick_equals_the_reference_euler_step(name: str, dim: int, discretization: str) -> None:
    alg = ALGORITHMS[name]
    rng = np.random.default_rng(11)
    n = 6
    graph = graphs.from_edges(n, [(0, 1, 1.0), (1, 2, 0.5), (2, 3, 2.0), (3, 4, 1.0), (4, 5, 1.5), (5, 0, 1.0),
                                  (1, 4, 0.7)], [1.0, 0.0, 0.4, 0.0, 0.0, 2.0])
    params = Params(k1=1.3, k2=1.7, l=0.8, c=0.6, tau=rng.uniform(0.5, 2.0, n), d0=0.2)
    leader = LeaderModel.build(alg.order, [Sine(1.0, 0.1)] * dim, rng.normal(size=dim), rng.normal(size=dim))
    problem = Problem(graph, alg, params, leader, rng.normal(size=(n, dim)), rng.normal(size=(n, dim)))
    y = problem.initial_state()
    y["f"] = {k: rng.normal(size=v.shape) if k != "d" else rng.uniform(0, 2, v.shape) for k, v in y["f"].items()}
    y["l"] = {k: rng.normal(size=v.shape) for k, v in y["l"].items()}
    if discretization == "implicit" and "d" in y["f"]:
        y["f"]["d"][::2] *= 2000.0  # wide enough to land on the sliding surface: both branches of the step
    t0 = 3.7
    u0 = leader.u0(t0)
    p = problem.vector_params()
    L, b = laplacian_operator(graph), graph.b.reshape(-1, 1)
    sent = leader.view(y["l"], u0, leader.u0_rate(t0))  # what the leader sends (du0 for designs that use it)
    obs = alg.observe(y["f"], sent, b, p)  # what every follower sends at t0
    if alg.refresh is not None:  # the discrete update at the tick (from those values), then the step
        y_sent, y = y, {"f": refresh_all(problem, p, y, t0), "l": y["l"]}
    else:
        y_sent = y
    dy, _, u, _ = derivatives(problem, L, b, p, u0, y)
    expected = euler_step(problem, L, b, p, u0, y, DT, discretization=discretization)["f"]
    if discretization == "implicit" and alg.discrete_step is not None:  # not vacuous: some steps differ
        explicit = euler_step(problem, L, b, p, u0, y, DT)["f"]
        own = "z" if "z" in alg.observer_states and alg.order == 1 else "u0_hat"
        same = np.isclose(expected[own], explicit[own], rtol=0, atol=1e-12).all(axis=1)
        assert same.any() and not same.all()
    for i, fid in enumerate(graph.ids):
        nbrs = {graph.ids[j]: w for j, w in graph.neighbours(i).items()}
        core = FollowerCore(RUN, fid, alg, params.for_follower(i), graph.b[i], nbrs, np.zeros(dim), np.zeros(dim),
                            discretization=discretization)
        core.state = {k: v[i].copy() for k, v in y_sent["f"].items()}
        for j in graph.neighbours(i):
            core.on_message(Message(RUN, graph.ids[j], fid, 0, t0, {q: obs[q][j] for q in alg.shared}), t0)
        if graph.b[i] > 0:
            core.on_message(Message(RUN, "leader", fid, 0, t0, {q: sent[q] for q in alg.leader_fields}), t0)
        core.tick(t0)
        np.testing.assert_allclose(core.telemetry()["u"], u[i], rtol=0, atol=1e-12)
        core.tick(t0 + DT)
        for k, v in y["f"].items():
            np.testing.assert_allclose(core.state[k], expected[k][i], rtol=0, atol=1e-12,
                                       err_msg=f"{name}: {fid}.{k}")
            if discretization == "explicit":
                np.testing.assert_allclose(core.state[k], v[i] + DT * dy["f"][k][i], rtol=0, atol=1e-12)
