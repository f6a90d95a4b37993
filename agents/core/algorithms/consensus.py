"""Baselines from the literature: consensus tracking without input estimation, first and second order."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from lftrack.agents.core.algorithm import Algorithm, Array, Leader, State
from lftrack.agents.core.params import Params

__all__ = ["ALGORITHMS", "CONSENSUS_FIRST_ORDER", "CONSENSUS_SECOND_ORDER"]


def observe(s: Mapping[str, Array], leader: Leader, b: Any, p: Params) -> State:
    return {k: s[k] for k in ("x", "v") if k in s}


def rhs_first(s: Mapping[str, Array], obs: Mapping[str, Array], nbr: Mapping[str, Array], leader: Leader, b: Any,
              p: Params) -> tuple[State, Array]:
    u = -p.k1 * (nbr["x"] + b * (s["x"] - leader["x0"]))
    return {"x": u}, u


def rhs_second(s: Mapping[str, Array], obs: Mapping[str, Array], nbr: Mapping[str, Array], leader: Leader, b: Any,
               p: Params) -> tuple[State, Array]:
    u = -p.k1 * (nbr["x"] + b * (s["x"] - leader["x0"])) - p.k2 * (nbr["v"] + b * (s["v"] - leader["v0"]))
    return {"x": s["v"], "v": u}, u


CONSENSUS_FIRST_ORDER = Algorithm(
    "consensus-first-order", 1, leader_fields=("x0",), shared=("x",), observer_states=(), observe=observe,
    rhs=rhs_first, summary="baseline: u_i = -k1 (sum a_ij (x_i - x_j) + b_i (x_i - x0))", recorded=("x", "u"))

CONSENSUS_SECOND_ORDER = Algorithm(
    "consensus-second-order", 2, leader_fields=("x0", "v0"), shared=("x", "v"), observer_states=(),
    observe=observe, rhs=rhs_second,
    summary="baseline with measured velocities, gains k1 (position), k2 (velocity)", recorded=("x", "v", "u"))

ALGORITHMS = (CONSENSUS_FIRST_ORDER, CONSENSUS_SECOND_ORDER)
