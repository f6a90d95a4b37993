"""Second-order tracking with no velocity sensors anywhere (Theorem 2). Plant ``x_i' = v_i, v_i' = u_i``."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from lftrack.agents.core.algorithm import Algorithm, Array, Leader, State
from lftrack.agents.core.algorithms._observers import position_observer, rebase_z
from lftrack.agents.core.discrete import Step, implicit_switching
from lftrack.agents.core.params import Params, adaptive_gain_rate, switching

__all__ = ["ALGORITHMS", "SECOND_ORDER"]


def observe(s: Mapping[str, Array], leader: Leader, b: Any, p: Params) -> State:
    return {
        "u0_hat": s["u0_hat"],
        "v0_hat": s["z"] + b * p.l * leader["x0"],  # v0-estimation (b)
        "x0_hat": s["x0_hat"],
        "v_hat": s["z_bar"] + p.l * s["x"],  # vi-estimation (b)
    }


def _sliding(s: Mapping[str, Array], nbr: Mapping[str, Array], leader: Leader, b: Any) -> Array:
    return nbr["u0_hat"] + b * (s["u0_hat"] - leader["u0"])  # u0-estimation-second


def rhs(s: Mapping[str, Array], obs: Mapping[str, Array], nbr: Mapping[str, Array], leader: Leader, b: Any,
        p: Params) -> tuple[State, Array]:
    u0_hat, v0_hat, v_hat = obs["u0_hat"], obs["v0_hat"], obs["v_hat"]
    u = -p.k1 * (s["x"] - s["x0_hat"]) - p.k2 * (v_hat - v0_hat) + u0_hat  # controller-second
    sliding = _sliding(s, nbr, leader, b)
    ds = {
        "x": s["v"],
        "v": u,
        "u0_hat": -sliding - s["d"] * switching(sliding, p),
        "d": adaptive_gain_rate(sliding, s["d"], p),
        "z": -b * p.l * s["z"] - b**2 * p.l**2 * leader["x0"] - nbr["v0_hat"] + u0_hat,  # v0-estimation
        "x0_hat": position_observer(s, v0_hat, nbr, leader, b, p),  # postion-filter-second
        "z_bar": -p.l * s["z_bar"] - p.l**2 * s["x"] + u,  # vi-estimation
    }
    return ds, u


def step_second(s: Mapping[str, Array], obs: Mapping[str, Array], nbr: Mapping[str, Array], leader: Leader,
                b: Any, p: Params, step: Step, ds: Mapping[str, Array]) -> State:
    r"""One step of length ``h`` with the ``sgn`` term of eq. ``u0-estimation-second`` taken implicitly.

    With the neighbours' ``u0_hat_j`` and the leader's ``u0`` held, ``s_i = sum_j a_ij (u0_hat_i - u0_hat_j)
    + b_i (u0_hat_i - u0)`` has the self-coefficient

    .. math::  \kappa_i = \partial s_i / \partial \hat u_{0,i} = \textstyle\sum_j a_{ij} + b_i
               \quad (\text{the } i\text{-th diagonal entry of } L + B).

    ``u0_hat_i' = f_i - d_i sgn(s_i)`` with ``f_i = -s_i`` (gain ``g = 1``);
    :func:`~lftrack.agents.core.discrete.implicit_switching` gives ``sigma = clip(s_pred / (h d_i kappa_i),
    -1, 1)`` with ``s_pred = (1 - h kappa_i) s_i``, and ``s_i^+``. Then ``u0_hat_i^+ = u0_hat_i + h (f_i - d_i
    sigma)``, ``d_i^+ = d_i + h tau_i |s_i^+|``; every other state takes the explicit Euler step.
    """
    ds, _ = rhs(s, obs, nbr, leader, b, p)
    sliding = _sliding(s, nbr, leader, b)
    sigma, s_end = implicit_switching(sliding, -sliding, step.degree + b, s["d"], step.h, p)
    ds["u0_hat"] = -sliding - s["d"] * sigma
    ds["d"] = adaptive_gain_rate(s_end, s["d"], p)
    return {k: v + step.h * ds[k] for k, v in s.items()}


SECOND_ORDER = Algorithm(
    "second-order", 2, leader_fields=("x0", "u0"), shared=("u0_hat", "v0_hat", "x0_hat"),
    observer_states=("u0_hat", "d", "z", "x0_hat", "z_bar"), observe=observe, rhs=rhs,
    summary="velocity-free second-order tracking (Theorem 2)",
    equations=("controller-second", "u0-estimation-second", "v0-estimation", "postion-filter-second",
               "vi-estimation"),
    estimates={"v0_hat": "v0", "v_hat": "v", "u0_hat": "u0", "x0_hat": "x0"},
    recorded=("x", "v", "u", "d", "x0_hat", "u0_hat", "v0_hat", "v_hat"), discrete_step=step_second, rebase=rebase_z)

ALGORITHMS = (SECOND_ORDER,)
