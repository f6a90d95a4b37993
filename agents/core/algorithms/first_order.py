"""First-order tracking with the distributed adaptive input observer (Theorem 1) and its simplified form
(Corollary). Plant ``x_i' = u_i``."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from lftrack.agents.core.algorithm import Algorithm, Array, Leader, State
from lftrack.agents.core.algorithms._observers import position_observer, rebase_z
from lftrack.agents.core.discrete import Step, implicit_switching
from lftrack.agents.core.params import Params, adaptive_gain_rate, switching

__all__ = ["ALGORITHMS", "FIRST_ORDER", "FIRST_ORDER_SIMPLIFIED"]


def observe(s: Mapping[str, Array], leader: Leader, b: Any, p: Params) -> State:
    # u0-estimation-first (b): u0_hat = z + b l x0
    return {"u0_hat": s["z"] + b * p.l * leader["x0"], "x0_hat": s["x0_hat"]}


def _sliding(obs: Mapping[str, Array], nbr: Mapping[str, Array], leader: Leader, b: Any, p: Params) -> Array:
    # u0-estimation-first: the sgn argument uses l b_i, as printed
    return nbr["u0_hat"] + p.l * b * (obs["u0_hat"] - leader["u0"])


def _dz_smooth(s: Mapping[str, Array], nbr: Mapping[str, Array], leader: Leader, b: Any, p: Params) -> Array:
    # u0-estimation-first (a) without its switching term; also all of u0-estimation-zero-first (a)
    return -b * p.l * s["z"] - b**2 * p.l**2 * leader["x0"] - nbr["u0_hat"]


def rhs_full(s: Mapping[str, Array], obs: Mapping[str, Array], nbr: Mapping[str, Array], leader: Leader, b: Any,
             p: Params) -> tuple[State, Array]:
    u0_hat = obs["u0_hat"]
    u = -p.k1 * (s["x"] - s["x0_hat"]) + u0_hat  # controller-first
    sliding = _sliding(obs, nbr, leader, b, p)
    ds = {
        "x": u,
        "z": _dz_smooth(s, nbr, leader, b, p) - s["d"] * switching(sliding, p),
        "d": adaptive_gain_rate(sliding, s["d"], p),  # adaptive-gain
        "x0_hat": position_observer(s, u0_hat, nbr, leader, b, p),
    }
    return ds, u


def step_full(s: Mapping[str, Array], obs: Mapping[str, Array], nbr: Mapping[str, Array], leader: Leader, b: Any,
              p: Params, step: Step, ds: Mapping[str, Array]) -> State:
    r"""One step of length ``h`` with the ``sgn`` term of eq. ``u0-estimation-first`` taken implicitly.

    With the neighbours' ``u0_hat_j`` and the leader's ``x0``, ``u0`` held over the step, the sliding variable
    ``s_i = sum_j a_ij (u0_hat_i - u0_hat_j) + l b_i (u0_hat_i - u0)`` depends on the agent's own state through
    ``u0_hat_i = z_i + b_i l x0`` only, with

    .. math::  \kappa_i = \partial s_i / \partial z_i = \textstyle\sum_j a_{ij} + l b_i
               \quad (= \deg_i + l b_i, \text{ the } i\text{-th diagonal entry of } L + lB = H_1).

    ``z_i' = f_i - d_i sgn(s_i)`` with ``f_i = -b_i l z_i - b_i^2 l^2 x0 - sum_j a_ij (u0_hat_i - u0_hat_j)``
    (gain ``g = 1``); :func:`~lftrack.agents.core.discrete.implicit_switching` gives ``sigma = clip(s_pred /
    (h d_i kappa_i), -1, 1)``, ``s_pred = s_i + h kappa_i f_i``, and ``s_i^+``. Then ``z_i^+ = z_i + h (f_i -
    d_i sigma)``, ``d_i^+ = d_i + h tau_i |s_i^+|`` (eq. ``adaptive-gain`` at the new point), and ``x``,
    ``x0_hat`` take the explicit Euler step with ``ds`` (eqs. ``controller-first``, ``postion-filter-first``).
    """
    dz = _dz_smooth(s, nbr, leader, b, p)
    sigma, s_end = implicit_switching(_sliding(obs, nbr, leader, b, p), dz, step.degree + p.l * b, s["d"], step.h, p)
    rate = {**ds, "z": dz - s["d"] * sigma, "d": adaptive_gain_rate(s_end, s["d"], p)}
    return {k: v + step.h * rate[k] for k, v in s.items()}


def rhs_simplified(s: Mapping[str, Array], obs: Mapping[str, Array], nbr: Mapping[str, Array], leader: Leader,
                   b: Any, p: Params) -> tuple[State, Array]:
    u0_hat = obs["u0_hat"]
    u = -p.k1 * (s["x"] - s["x0_hat"]) + u0_hat  # controller-first
    dz = _dz_smooth(s, nbr, leader, b, p)  # u0-estimation-zero-first
    return {"x": u, "z": dz, "x0_hat": position_observer(s, u0_hat, nbr, leader, b, p)}, u


FIRST_ORDER = Algorithm(
    "first-order", 1, leader_fields=("x0", "u0"), shared=("u0_hat", "x0_hat"), observer_states=("z", "d", "x0_hat"),
    observe=observe, rhs=rhs_full, summary="adaptive sliding-mode input observer (Theorem 1)",
    equations=("controller-first", "u0-estimation-first", "postion-filter-first"),
    estimates={"u0_hat": "u0", "x0_hat": "x0"}, recorded=("x", "u", "d", "x0_hat", "u0_hat"),
    discrete_step=step_full, rebase=rebase_z)

FIRST_ORDER_SIMPLIFIED = Algorithm(  # no sgn term: explicit Euler is its only discretization
    "first-order-simplified", 1, leader_fields=("x0",), shared=("u0_hat", "x0_hat"), observer_states=("z", "x0_hat"),
    observe=observe, rhs=rhs_simplified, summary="simplified input observer, valid when du0/dt -> 0 (Corollary)",
    equations=("controller-first", "u0-estimation-zero-first", "postion-filter-first"),
    estimates={"u0_hat": "u0", "x0_hat": "x0"}, recorded=("x", "u", "x0_hat", "u0_hat"), rebase=rebase_z)

ALGORITHMS = (FIRST_ORDER, FIRST_ORDER_SIMPLIFIED)
