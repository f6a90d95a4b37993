r"""The paper's algorithms and two baselines, each written once as one follower's local equations.

An algorithm sees, for follower ``i``:

- its own state ``s`` (plant ``x`` [, ``v``] and observer states), a mapping of arrays;
- the leader values it receives, ``leader`` (``x0``, ``u0`` [, ``v0``]); ``b`` is its leader weight ``b_i``;
- its **neighbour terms** ``nbr[q] = sum_j a_ij (q_i - q_j)`` for each exchanged quantity ``q``.

Shapes are ``(dim,)`` with scalar ``b`` in an agent, or ``(N, dim)`` with ``b`` of shape ``(N, 1)`` in the
reference simulator, where ``nbr[q] = L @ Q``. Nothing here does I/O, reads a clock or draws randomness.

Each algorithm has two pure functions:

``observe(s, leader, b, p)``
    The estimates that are algebraic in the state (``u0_hat = z + b l x0`` …); the ones named in
    ``shared`` are what the follower publishes to its neighbours.
``rhs(s, obs, nbr, leader, b, p) -> (ds, u)``
    The time derivative of every state entry and the control ``u_i``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lftrack.agents.core.params import Params, adaptive_gain_rate, switching

__all__ = ["ALGORITHMS", "Algorithm", "Array", "State", "get_algorithm"]

Array = np.ndarray
State = dict[str, Array]
Leader = Mapping[str, Array]
Observe = Callable[[Mapping[str, Array], Leader, Any, Params], State]
Rhs = Callable[[Mapping[str, Array], Mapping[str, Array], Mapping[str, Array], Leader, Any, Params],
               tuple[State, Array]]


@dataclass(frozen=True)
class Algorithm:
    """One tracking algorithm: its wiring facts and its two pure functions."""

    name: str
    order: int  # 1: x' = u; 2: x' = v, v' = u
    leader_fields: tuple[str, ...]  # what the leader sends to followers with b_i > 0
    shared: tuple[str, ...]  # what a follower sends to its follower neighbours
    observer_states: tuple[str, ...]  # integrated observer states besides the plant
    observe: Observe
    rhs: Rhs
    summary: str = ""
    equations: tuple[str, ...] = field(default=())  # the paper's equation labels

    @property
    def plant_states(self) -> tuple[str, ...]:
        return ("x",) if self.order == 1 else ("x", "v")

    @property
    def states(self) -> tuple[str, ...]:
        return self.plant_states + self.observer_states

    def initial_state(self, x: Array, v: Array | None, p: Params) -> State:
        """Plant at ``x`` (``v``), every observer state zero except ``d = d0`` (the scenario's choice)."""
        s: State = {"x": np.array(x, dtype=float)}
        if self.order == 2:
            if v is None:
                raise ValueError(f"{self.name} is second order: initial velocities are required")
            s["v"] = np.array(v, dtype=float)
        for name in self.observer_states:
            s[name] = np.full_like(s["x"], p.d0 if name == "d" else 0.0)
        return s


# --- first order -------------------------------------------------------------------------------


def _observe_first(s: Mapping[str, Array], leader: Leader, b: Any, p: Params) -> State:
    # u0-estimation-first (b): u0_hat = z + b l x0
    return {"u0_hat": s["z"] + b * p.l * leader["x0"], "x0_hat": s["x0_hat"]}


def _position_observer(s: Mapping[str, Array], x0_rate: Array, nbr: Mapping[str, Array],
                       leader: Leader, b: Any, p: Params) -> Array:
    # postion-filter-first / postion-filter-second: -c [sum a (x0h_i - x0h_j) + b (x0h_i - x0)] + rate
    return -p.c * (nbr["x0_hat"] + b * (s["x0_hat"] - leader["x0"])) + x0_rate


def _rhs_first_full(s: Mapping[str, Array], obs: Mapping[str, Array], nbr: Mapping[str, Array],
                    leader: Leader, b: Any, p: Params) -> tuple[State, Array]:
    u0_hat = obs["u0_hat"]
    u = -p.k1 * (s["x"] - s["x0_hat"]) + u0_hat  # controller-first
    # u0-estimation-first: the sgn argument uses l b_i, as printed
    sliding = nbr["u0_hat"] + p.l * b * (u0_hat - leader["u0"])
    dz = -b * p.l * s["z"] - b**2 * p.l**2 * leader["x0"] - nbr["u0_hat"] - s["d"] * switching(sliding, p)
    ds = {
        "x": u,
        "z": dz,
        "d": adaptive_gain_rate(sliding, s["d"], p),  # adaptive-gain
        "x0_hat": _position_observer(s, u0_hat, nbr, leader, b, p),
    }
    return ds, u


def _rhs_first_simplified(s: Mapping[str, Array], obs: Mapping[str, Array], nbr: Mapping[str, Array],
                          leader: Leader, b: Any, p: Params) -> tuple[State, Array]:
    u0_hat = obs["u0_hat"]
    u = -p.k1 * (s["x"] - s["x0_hat"]) + u0_hat  # controller-first
    dz = -b * p.l * s["z"] - b**2 * p.l**2 * leader["x0"] - nbr["u0_hat"]  # u0-estimation-zero-first
    return {"x": u, "z": dz, "x0_hat": _position_observer(s, u0_hat, nbr, leader, b, p)}, u


# --- second order ------------------------------------------------------------------------------


def _observe_second(s: Mapping[str, Array], leader: Leader, b: Any, p: Params) -> State:
    return {
        "u0_hat": s["u0_hat"],
        "v0_hat": s["z"] + b * p.l * leader["x0"],  # v0-estimation (b)
        "x0_hat": s["x0_hat"],
        "v_hat": s["z_bar"] + p.l * s["x"],  # vi-estimation (b)
    }


def _rhs_second(s: Mapping[str, Array], obs: Mapping[str, Array], nbr: Mapping[str, Array],
                leader: Leader, b: Any, p: Params) -> tuple[State, Array]:
    u0_hat, v0_hat, v_hat = obs["u0_hat"], obs["v0_hat"], obs["v_hat"]
    u = -p.k1 * (s["x"] - s["x0_hat"]) - p.k2 * (v_hat - v0_hat) + u0_hat  # controller-second
    sliding = nbr["u0_hat"] + b * (u0_hat - leader["u0"])  # u0-estimation-second
    ds = {
        "x": s["v"],
        "v": u,
        "u0_hat": -sliding - s["d"] * switching(sliding, p),
        "d": adaptive_gain_rate(sliding, s["d"], p),
        "z": -b * p.l * s["z"] - b**2 * p.l**2 * leader["x0"] - nbr["v0_hat"] + u0_hat,  # v0-estimation
        "x0_hat": _position_observer(s, v0_hat, nbr, leader, b, p),  # postion-filter-second
        "z_bar": -p.l * s["z_bar"] - p.l**2 * s["x"] + u,  # vi-estimation
    }
    return ds, u


# --- baselines (no input estimation) -----------------------------------------------------------


def _observe_plant(s: Mapping[str, Array], leader: Leader, b: Any, p: Params) -> State:
    return {k: s[k] for k in ("x", "v") if k in s}


def _rhs_consensus_first(s: Mapping[str, Array], obs: Mapping[str, Array], nbr: Mapping[str, Array],
                         leader: Leader, b: Any, p: Params) -> tuple[State, Array]:
    u = -p.k1 * (nbr["x"] + b * (s["x"] - leader["x0"]))
    return {"x": u}, u


def _rhs_consensus_second(s: Mapping[str, Array], obs: Mapping[str, Array], nbr: Mapping[str, Array],
                          leader: Leader, b: Any, p: Params) -> tuple[State, Array]:
    u = -p.k1 * (nbr["x"] + b * (s["x"] - leader["x0"])) - p.k2 * (nbr["v"] + b * (s["v"] - leader["v0"]))
    return {"x": s["v"], "v": u}, u


ALGORITHMS: dict[str, Algorithm] = {
    a.name: a
    for a in (
        Algorithm("first-order", 1, ("x0", "u0"), ("u0_hat", "x0_hat"), ("z", "d", "x0_hat"),
                  _observe_first, _rhs_first_full,
                  "adaptive sliding-mode input observer (Theorem 1)",
                  ("controller-first", "u0-estimation-first", "postion-filter-first")),
        Algorithm("first-order-simplified", 1, ("x0",), ("u0_hat", "x0_hat"), ("z", "x0_hat"),
                  _observe_first, _rhs_first_simplified,
                  "simplified input observer, valid when du0/dt -> 0 (Corollary)",
                  ("controller-first", "u0-estimation-zero-first", "postion-filter-first")),
        Algorithm("second-order", 2, ("x0", "u0"), ("u0_hat", "v0_hat", "x0_hat"),
                  ("u0_hat", "d", "z", "x0_hat", "z_bar"), _observe_second, _rhs_second,
                  "velocity-free second-order tracking (Theorem 2)",
                  ("controller-second", "u0-estimation-second", "v0-estimation",
                   "postion-filter-second", "vi-estimation")),
        Algorithm("consensus-first-order", 1, ("x0",), ("x",), (), _observe_plant, _rhs_consensus_first,
                  "baseline: u_i = -k1 (sum a_ij (x_i - x_j) + b_i (x_i - x0))"),
        Algorithm("consensus-second-order", 2, ("x0", "v0"), ("x", "v"), (), _observe_plant,
                  _rhs_consensus_second, "baseline with measured velocities, gains k1 (position), k2 (velocity)"),
    )
}


def get_algorithm(name: str) -> Algorithm:
    """Look an algorithm up by name, with the list of choices in the error."""
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; choose one of {sorted(ALGORITHMS)}") from None
