"""The implemented right-hand sides obey the paper's error equations exactly, at random states.

For random graphs, states and leader values we evaluate the whole system's derivative and check the
error dynamics written in the paper's proofs: eu-dynamics-first, ex-dynamics-first, e-dynamics-first,
u0-dynamics-second, e0v-dynamics, ex-dynamics-second, ev-dynamics and e-dynamics-second.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lftrack.agents.core import graph as graphs
from lftrack.agents.core.algorithms import get_algorithm
from lftrack.agents.core.leader import LeaderModel
from lftrack.agents.core.params import Params
from lftrack.agents.core.profiles import Sine
from lftrack.agents.core.reference import Problem, derivatives

N_DIM = 2


def _setup(name: str, n: int, seed: int, l: float, c: float):
    rng = np.random.default_rng(seed)
    g = graphs.random_connected(n, n, seed, leader_to=[0])
    g = graphs.Graph(g.A, np.where(rng.random(n) < 0.4, rng.uniform(0.5, 2.0, n), 0.0) + g.b)
    alg = get_algorithm(name)
    p = Params(k1=rng.uniform(0.5, 2), k2=rng.uniform(0.5, 3), l=l, c=c, tau=1.0)
    leader = LeaderModel.build(alg.order, [Sine(1.0, 0.1)] * N_DIM, rng.normal(size=N_DIM), rng.normal(size=N_DIM))
    prob = Problem(g, alg, p, leader, rng.normal(size=(n, N_DIM)), rng.normal(size=(n, N_DIM)))
    y = prob.initial_state()
    y = {grp: {k: rng.normal(size=v.shape) for k, v in y[grp].items()} for grp in y}
    y["f"]["d"] = np.abs(y["f"]["d"]) if "d" in y["f"] else None
    y["f"] = {k: v for k, v in y["f"].items() if v is not None}
    u0, u0_rate = rng.normal(size=N_DIM), rng.normal(size=N_DIM)
    return prob, y, u0, u0_rate


def _errors_rate(prob, y, u0, u0_rate):
    """Time derivative of each error, computed from the implemented rhs by the chain rule."""
    L = prob.graph.laplacian()
    b = prob.graph.b.reshape(-1, 1)
    p = prob.vector_params()
    dy, obs, u, _ = derivatives(prob, L, b, p, u0, y)
    return obs, u, dy["f"], dy["l"], p, b


@settings(max_examples=40, deadline=None)
@given(n=st.integers(2, 9), seed=st.integers(0, 10_000), l=st.floats(0.2, 3), c=st.floats(0.1, 3))
def test_first_order_error_equations(n: int, seed: int, l: float, c: float) -> None:
    prob, y, u0, u0_rate = _setup("first-order", n, seed, l, c)
    obs, _, df, dl, p, b = _errors_rate(prob, y, u0, u0_rate)
    H1, H2 = prob.graph.H(l), prob.graph.H(1.0)
    e_u = obs["u0_hat"] - u0
    e_x = y["f"]["x0_hat"] - y["l"]["x"]
    e = y["f"]["x"] - y["l"]["x"]
    # u0_hat = z + b l x0 and x0' = u0, so e_u' = z' + b l u0 - u0'
    de_u = df["z"] + b * l * dl["x"] - u0_rate
    np.testing.assert_allclose(de_u, -H1 @ e_u - y["f"]["d"] * np.sign(H1 @ e_u) - u0_rate, atol=1e-9)
    np.testing.assert_allclose(df["d"], np.abs(H1 @ e_u), atol=1e-9)  # adaptive-gain with tau = 1
    np.testing.assert_allclose(df["x0_hat"] - dl["x"], -c * H2 @ e_x + e_u, atol=1e-9)  # ex-dynamics-first
    np.testing.assert_allclose(df["x"] - dl["x"], -p.k1 * e + p.k1 * e_x + e_u, atol=1e-9)  # e-dynamics-first


@settings(max_examples=40, deadline=None)
@given(n=st.integers(2, 9), seed=st.integers(0, 10_000), l=st.floats(0.2, 3), c=st.floats(0.1, 3))
def test_simplified_first_order_error_equation(n: int, seed: int, l: float, c: float) -> None:
    prob, y, u0, u0_rate = _setup("first-order-simplified", n, seed, l, c)
    obs, _, df, dl, _, b = _errors_rate(prob, y, u0, u0_rate)
    e_u = obs["u0_hat"] - u0
    de_u = df["z"] + b * l * dl["x"] - u0_rate
    np.testing.assert_allclose(de_u, -prob.graph.H(l) @ e_u - u0_rate, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(2, 9), seed=st.integers(0, 10_000), l=st.floats(0.2, 3), c=st.floats(0.1, 3))
def test_second_order_error_equations(n: int, seed: int, l: float, c: float) -> None:
    prob, y, u0, u0_rate = _setup("second-order", n, seed, l, c)
    obs, _, df, dl, p, b = _errors_rate(prob, y, u0, u0_rate)
    H1, H2 = prob.graph.H(l), prob.graph.H(1.0)
    f, x0, v0 = y["f"], y["l"]["x"], y["l"]["v"]
    e_u = f["u0_hat"] - u0
    e_0v = obs["v0_hat"] - v0
    e_x = f["x0_hat"] - x0
    e_v = obs["v_hat"] - f["v"]
    np.testing.assert_allclose(df["u0_hat"] - u0_rate, -H2 @ e_u - f["d"] * np.sign(H2 @ e_u) - u0_rate,
                               atol=1e-9)  # u0-dynamics-second
    # v0_hat = z + b l x0, x0' = v0, v0' = u0
    np.testing.assert_allclose(df["z"] + b * l * dl["x"] - dl["v"], -H1 @ e_0v + e_u, atol=1e-9)  # e0v-dynamics
    np.testing.assert_allclose(df["x0_hat"] - dl["x"], -c * H2 @ e_x + e_0v, atol=1e-9)  # ex-dynamics-second
    # v_hat = z_bar + l x
    np.testing.assert_allclose(df["z_bar"] + l * df["x"] - df["v"], -l * e_v, atol=1e-9)  # ev-dynamics
    e_pos, e_vel = f["x"] - x0, f["v"] - v0
    np.testing.assert_allclose(df["x"] - dl["x"], e_vel, atol=1e-9)  # e-dynamics-second, F1 and F2
    np.testing.assert_allclose(df["v"] - dl["v"], -p.k1 * e_pos - p.k2 * e_vel - p.k2 * e_v + p.k2 * e_0v
                               + p.k1 * e_x + e_u, atol=1e-9)


@pytest.mark.parametrize("name", ["consensus-first-order", "consensus-second-order"])
def test_baselines_are_consensus_laws(name: str) -> None:
    prob, y, u0, _ = _setup(name, 6, 3, 1.0, 1.0)
    _, u, _, _, p, _ = _errors_rate(prob, y, u0, 0.0)
    H = prob.graph.H(1.0)
    e = y["f"]["x"] - y["l"]["x"]
    expected = -p.k1 * H @ e
    if name == "consensus-second-order":
        expected = expected - p.k2 * H @ (y["f"]["v"] - y["l"]["v"])
    np.testing.assert_allclose(u, expected, atol=1e-9)
