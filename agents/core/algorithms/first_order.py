"""First-order tracking with the distributed adaptive input observer (Theorem 1) and its simplified form
(Corollary). Plant ``x_i' = u_i``."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from lftrack.agents.core.algorithm import Algorithm, Array, Leader, State
from lftrack.agents.core.algorithms._observers import position_observer
from lftrack.agents.core.params import Params, adaptive_gain_rate, switching

__all__ = ["ALGORITHMS", "FIRST_ORDER", "FIRST_ORDER_SIMPLIFIED"]


def observe(s: Mapping[str, Array], leader: Leader, b: Any, p: Params) -> State:
    # u0-estimation-first (b): u0_hat = z + b l x0
    return {"u0_hat": s["z"] + b * p.l * leader["x0"], "x0_hat": s["x0_hat"]}


def rhs_full(s: Mapping[str, Array], obs: Mapping[str, Array], nbr: Mapping[str, Array], leader: Leader, b: Any,
             p: Params) -> tuple[State, Array]:
    u0_hat = obs["u0_hat"]
    u = -p.k1 * (s["x"] - s["x0_hat"]) + u0_hat  # controller-first
    # u0-estimation-first: the sgn argument uses l b_i, as printed
    sliding = nbr["u0_hat"] + p.l * b * (u0_hat - leader["u0"])
    dz = -b * p.l * s["z"] - b**2 * p.l**2 * leader["x0"] - nbr["u0_hat"] - s["d"] * switching(sliding, p)
    ds = {
        "x": u,
        "z": dz,
        "d": adaptive_gain_rate(sliding, s["d"], p),  # adaptive-gain
        "x0_hat": position_observer(s, u0_hat, nbr, leader, b, p),
    }
    return ds, u


def rhs_simplified(s: Mapping[str, Array], obs: Mapping[str, Array], nbr: Mapping[str, Array], leader: Leader,
                   b: Any, p: Params) -> tuple[State, Array]:
    u0_hat = obs["u0_hat"]
    u = -p.k1 * (s["x"] - s["x0_hat"]) + u0_hat  # controller-first
    dz = -b * p.l * s["z"] - b**2 * p.l**2 * leader["x0"] - nbr["u0_hat"]  # u0-estimation-zero-first
    return {"x": u, "z": dz, "x0_hat": position_observer(s, u0_hat, nbr, leader, b, p)}, u


FIRST_ORDER = Algorithm(
    "first-order", 1, leader_fields=("x0", "u0"), shared=("u0_hat", "x0_hat"), observer_states=("z", "d", "x0_hat"),
    observe=observe, rhs=rhs_full, summary="adaptive sliding-mode input observer (Theorem 1)",
    equations=("controller-first", "u0-estimation-first", "postion-filter-first"),
    estimates={"u0_hat": "u0", "x0_hat": "x0"}, recorded=("x", "u", "d", "x0_hat", "u0_hat"))

FIRST_ORDER_SIMPLIFIED = Algorithm(
    "first-order-simplified", 1, leader_fields=("x0",), shared=("u0_hat", "x0_hat"), observer_states=("z", "x0_hat"),
    observe=observe, rhs=rhs_simplified, summary="simplified input observer, valid when du0/dt -> 0 (Corollary)",
    equations=("controller-first", "u0-estimation-zero-first", "postion-filter-first"),
    estimates={"u0_hat": "u0", "x0_hat": "x0"}, recorded=("x", "u", "x0_hat", "u0_hat"))

ALGORITHMS = (FIRST_ORDER, FIRST_ORDER_SIMPLIFIED)
