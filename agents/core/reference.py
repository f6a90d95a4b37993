"""The ideal-graph reference: every agent at once, instant lossless exchange, fixed-step integration.

The neighbour terms of all followers are ``L @ Q`` (sparse, ``O(edges)``), the leader terms are
``b * (...)`` with ``b`` of shape ``(N, 1)``: the same local equations as an agent, vectorized.

``discretization = "implicit"`` (Euler only) takes each step with the algorithm's ``discrete_step``
(:mod:`lftrack.agents.core.discrete`), every follower with its neighbours' values held over the step, as
the agents do; RK4 and ``"explicit"`` integrate the equations as printed.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from lftrack.agents.core.algorithm import Algorithm, NeighbourEntry, State
from lftrack.agents.core.discrete import DISCRETIZATIONS, Step
from lftrack.agents.core.graph import Graph
from lftrack.agents.core.leader import LeaderModel
from lftrack.agents.core.params import Params

__all__ = ["METHODS", "Problem", "derivatives", "euler_step", "laplacian_operator", "refresh_all", "simulate"]

METHODS = ("euler", "rk4")
DENSE_BELOW = 256  # below this many followers a dense L @ Q beats CSR


@dataclass(frozen=True)
class Problem:
    """Everything the ideal run needs. ``x_init``/``v_init`` have shape ``(N, dim)``."""

    graph: Graph
    algorithm: Algorithm
    params: Params
    leader: LeaderModel
    x_init: np.ndarray
    v_init: np.ndarray | None = None

    def initial_state(self) -> dict[str, State]:
        p = self.vector_params()
        return {"f": self.algorithm.initial_state(self.x_init, self.v_init, p),
                "l": self.leader.initial_state()}

    def vector_params(self) -> Params:
        """``Params`` with ``tau`` shaped ``(N, 1)`` to broadcast over followers."""
        tau = np.broadcast_to(np.asarray(self.params.tau, dtype=float), (self.graph.n,)).reshape(-1, 1)
        return Params(**{**self.params.__dict__, "tau": tau})


Combined = dict[str, State]
Laplacian = np.ndarray | sp.csr_array


def derivatives(problem: Problem, L: Laplacian, b: np.ndarray, p: Params, u0: np.ndarray,
                y: Mapping[str, State]) -> tuple[Combined, State, np.ndarray, dict]:
    """Right-hand side of the whole system at leader input ``u0``; also the observations, ``u``, leader view."""
    dy, obs, _, u, leader = _evaluate(problem, L, b, p, u0, y)
    return dy, obs, u, leader


def _evaluate(problem: Problem, L: Laplacian, b: np.ndarray, p: Params, u0: np.ndarray,
              y: Mapping[str, State]) -> tuple[Combined, State, State, np.ndarray, dict]:
    """:func:`derivatives` plus the neighbour terms ``nbr``."""
    alg = problem.algorithm
    leader = problem.leader.view(y["l"], u0)
    obs = alg.observe(y["f"], leader, b, p)
    nbr = {q: L @ obs[q] for q in alg.shared}
    if alg.neighbour_view:
        df, u = _rhs_with_views(problem, obs, nbr, leader, b, p, y["f"])
    else:
        df, u = alg.rhs(y["f"], obs, nbr, leader, b, p)
    return {"f": df, "l": problem.leader.rhs(y["l"], u0)}, obs, nbr, u, leader


def euler_step(problem: Problem, L: Laplacian, b: np.ndarray, p: Params, u0: np.ndarray, y: Mapping[str, State],
               dt: float, *, discretization: str = "explicit") -> Combined:
    """One Euler step of the whole system from ``y`` at leader input ``u0``, as :func:`simulate` takes it."""
    dy, obs, nbr, _, leader = _evaluate(problem, L, b, p, u0, y)
    return _euler_step(problem.algorithm, y, dy, obs, nbr, leader, b, p, _step(L, dt), discretization == "implicit")


def _step(L: Laplacian, dt: float) -> Step:
    return Step(dt, np.asarray(L.diagonal(), dtype=float).reshape(-1, 1))  # d (L @ Q)_i / d Q_i = L_ii


def _euler_step(alg: Algorithm, y: Mapping[str, State], dy: Combined, obs: State, nbr: State,
                leader: Mapping[str, np.ndarray], b: np.ndarray, p: Params, step: Step, implicit: bool) -> Combined:
    return {"f": alg.advance(y["f"], obs, nbr, leader, b, p, step, ds=dy["f"], implicit=implicit),
            "l": {n: v + step.h * dy["l"][n] for n, v in y["l"].items()}}


def _ideal_views(problem: Problem, obs: State, leader: Mapping[str, np.ndarray],
                 t: float) -> list[dict[str, NeighbourEntry]]:
    """Per follower, the per-sender view of the ideal graph: every neighbour's current value, age 0."""
    alg, g = problem.algorithm, problem.graph
    views = []
    for i in range(g.n):
        view = {g.ids[j]: NeighbourEntry({q: obs[q][j] for q in alg.shared}, t, 0.0, w)
                for j, w in g.neighbours(i).items()}
        if g.b[i] > 0:
            view["leader"] = NeighbourEntry({q: leader[q] for q in alg.leader_fields}, t, 0.0, float(g.b[i]))
        views.append(view)
    return views


def _rhs_with_views(problem: Problem, obs: State, nbr: State, leader: Mapping[str, np.ndarray], b: np.ndarray,
                    p: Params, f: State) -> tuple[State, np.ndarray]:
    """An algorithm that reads per-neighbour views: follower by follower, every value fresh (age 0)."""
    alg = problem.algorithm
    parts = [alg.rhs({k: v[i] for k, v in f.items()}, {k: v[i] for k, v in obs.items()},
                     {k: v[i] for k, v in nbr.items()}, leader, float(b[i, 0]), p.for_follower(i), view=view)
             for i, view in enumerate(_ideal_views(problem, obs, leader, 0.0))]
    return {k: np.stack([d[k] for d, _ in parts]) for k in parts[0][0]}, np.stack([u for _, u in parts])


def refresh_all(problem: Problem, p: Params, y: Mapping[str, State], t: float) -> State:
    """Every follower's :attr:`Algorithm.refresh` at time ``t`` on the ideal graph (from the current values of
    its neighbours and the leader: information moves one hop per step)."""
    alg, lm = problem.algorithm, problem.leader
    leader = lm.view(y["l"], lm.u0(t), lm.u0_rate(t))
    obs = alg.observe(y["f"], leader, problem.graph.b.reshape(-1, 1), p)
    new = {k: v.copy() for k, v in y["f"].items()}
    for i, view in enumerate(_ideal_views(problem, obs, leader, t)):
        for k, v in alg.refresh({k: v[i] for k, v in y["f"].items()}, view, t, p.for_follower(i)).items():  # type: ignore[misc]
            new[k][i] = v
    return new


def laplacian_operator(graph: Graph, dense_below: int | None = None) -> Laplacian:
    """``L`` dense below ``dense_below`` followers (default :data:`DENSE_BELOW`; faster there), CSR above."""
    L = graph.laplacian()
    return L.toarray() if graph.n < (DENSE_BELOW if dense_below is None else dense_below) else L


def _axpy(y: Combined, h: float, dy: Combined) -> Combined:
    return {g: {k: y[g][k] + h * dy[g][k] for k in y[g]} for g in y}


def _euler(f: Callable[[int, Combined], Combined], k: int, y: Combined, dt: float, k1: Combined) -> Combined:
    return _axpy(y, dt, k1)


def _rk4(f: Callable[[int, Combined], Combined], k: int, y: Combined, dt: float, k1: Combined) -> Combined:
    # f takes the half-step index: 2k is t_k, 2k + 1 is t_k + dt / 2
    k2 = f(2 * k + 1, _axpy(y, dt / 2, k1))
    k3 = f(2 * k + 1, _axpy(y, dt / 2, k2))
    k4 = f(2 * k + 2, _axpy(y, dt, k3))
    return {g: {n: y[g][n] + dt / 6 * (k1[g][n] + 2 * (k2[g][n] + k3[g][n]) + k4[g][n]) for n in y[g]}
            for g in y}


def simulate(problem: Problem, *, duration: float, dt: float, method: str = "rk4",
             record_dt: float | None = None, progress: Callable[[float], None] | None = None,
             discretization: str = "explicit") -> dict[str, np.ndarray]:
    """Integrate the ideal system from 0 to ``duration`` with fixed step ``dt``.

    ``discretization`` is ``"explicit"`` (the equations as printed) or ``"implicit"`` (the algorithm's
    ``discrete_step``, Euler only; an algorithm without one takes explicit Euler steps).

    Returns the time series: ``t`` (T,), leader ``x0``, ``v0``, ``u0`` (T, dim) and every recorded
    follower signal the algorithm records (:attr:`Algorithm.recorded`), shape (T, N, dim). The grid is every
    ``record_dt`` (rounded to a multiple of ``dt``; default every step) and always holds the final time.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if discretization not in DISCRETIZATIONS:
        raise ValueError(f"discretization must be one of {DISCRETIZATIONS}, got {discretization!r}")
    implicit = discretization == "implicit"
    if implicit and method != "euler":
        raise ValueError("the implicit discretization is an Euler step: use method='euler' (RK4 integrates the "
                         "equations as printed)")
    if not (dt > 0 and duration > 0 and np.isfinite(dt) and np.isfinite(duration)):
        raise ValueError(f"dt and duration must be > 0, got dt={dt}, duration={duration}")
    problem.graph.require_reachable()
    steps = max(1, round(duration / dt))
    every = max(1, round((record_dt or dt) / dt))
    rec_steps = np.unique(np.r_[np.arange(0, steps + 1, every), steps])
    L = laplacian_operator(problem.graph)
    b = problem.graph.b.reshape(-1, 1)
    p = problem.vector_params()
    u0_half = problem.leader.u0_table(np.arange(2 * steps + 1) * (dt / 2))  # u0 at every half step
    step = _rk4 if method == "rk4" else _euler
    alg, ctx = problem.algorithm, _step(L, dt)

    def f(half: int, y: Combined) -> Combined:
        return derivatives(problem, L, b, p, u0_half[half], y)[0]

    y = problem.initial_state()
    recorded = problem.algorithm.recorded
    out: dict[str, np.ndarray] = {}
    n_rec, row = len(rec_steps), 0
    refresh = alg.refresh is not None
    for k in range(steps + 1):
        if refresh:
            y = {"f": refresh_all(problem, p, y, k * dt), "l": y["l"]}
        dy, obs, nbr, u, leader = _evaluate(problem, L, b, p, u0_half[2 * k], y)
        if k == rec_steps[row]:
            values = {**y["f"], **obs, "u": u, **{f"{q}_l": leader[q] for q in ("x0", "v0", "u0")}}
            if not out:
                out = {name: np.empty((n_rec, *np.shape(v))) for name, v in values.items()
                       if name in recorded or name.endswith("_l")}
            for name in out:
                out[name][row] = values[name]
            row += 1
            if progress is not None:
                progress(k * dt)
        if k < steps and implicit:
            y = _euler_step(alg, y, dy, obs, nbr, leader, b, p, ctx, True)
        elif k < steps:
            y = step(f, k, y, dt, dy)
    ts = {"t": rec_steps * dt}
    ts.update({q: out.pop(f"{q}_l") for q in ("x0", "v0", "u0")})
    ts.update(out)
    return ts
