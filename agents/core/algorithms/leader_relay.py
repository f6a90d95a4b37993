r"""``leader-relay``: a delay-aware comparator — NOT the paper's design.

The paper's observers estimate a moving leader from disagreements that are a delay old on every hop. This
design uses what the messages carry instead: the time stamps on the run's **shared clock** and the leader's
own **input**. Every follower keeps the freshest copy (by leader time) of the leader's state it has heard —
from the leader itself (followers with ``b_i > 0``) or relayed by any neighbour — and forwards it; between
copies it extrapolates the leader to its own time with the input and its rate:

.. math::

    \tau = t - t_0^r, \quad \hat x_0 = x_0^r + \hat v_0 \tau + \tfrac12 u_0^r \tau^2 \ (\text{order 2}),
    \quad \hat u_0 = u_0^r + \dot u_0^r \tau

(first order: :math:`\hat x_0 = x_0^r + u_0^r \tau + \tfrac12 \dot u_0^r \tau^2`), integrated between ticks
(``x0p`` / ``v0p`` / ``u0p`` states) and reset whenever a fresher copy arrives. The control tracks the
prediction: :math:`u_i = -k_1 (x_i - \hat x_0) + \hat u_0` (order 2 adds :math:`-k_2 (v_i - \hat v_0)` and
measures its own velocity, like the consensus baseline).

Assumptions, stated because the paper does not make them: agents share a clock (the run's ``t0``; clock
offsets bias the prediction by ``offset × leader speed``), the leader sends its input ``u0`` and its rate
``du0`` besides ``x0`` (``v0``), and a relayed value is trusted as sent.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from lftrack.agents.core.algorithm import Algorithm, Array, Leader, NeighbourEntry, State
from lftrack.agents.core.params import Params

__all__ = ["ALGORITHMS", "LEADER_RELAY_FIRST_ORDER", "LEADER_RELAY_SECOND_ORDER"]


def _freshest(s: Mapping[str, Array], view: Mapping[str, NeighbourEntry],
              names: tuple[str, ...]) -> tuple[float, dict[str, Array]] | None:
    """The freshest copy (leader time, values) among the leader's message and the neighbours' relays, if it is
    fresher than the one held."""
    best_t = float(s["t0r"][0]) if s["heard"][0] > 0 else -np.inf
    best: dict[str, Array] | None = None
    for sender, entry in view.items():
        if sender == "leader":
            t, values = entry.stamp, {f"{q}r": entry.values[q] for q in names}
        elif entry.values["heard"][0] > 0:
            t, values = float(entry.values["t0r"][0]), {f"{q}r": entry.values[f"{q}r"] for q in names}
        else:
            continue
        if t > best_t:
            best_t, best = t, values
    return None if best is None else (best_t, best)


def _adopt(s: Mapping[str, Array], view: Mapping[str, NeighbourEntry], now: float,
           names: tuple[str, ...]) -> tuple[float, dict[str, Array], State] | None:
    found = _freshest(s, view, names)
    if found is None:
        return None
    t0, copy = found
    new = {**copy, "t0r": np.full_like(s["x"], t0), "heard": np.ones_like(s["x"]),
           "u0p": copy["u0r"] + copy["du0r"] * (now - t0)}
    return now - t0, copy, new


def refresh_first(s: Mapping[str, Array], view: Mapping[str, NeighbourEntry], now: float, p: Params) -> State:
    """Adopt a fresher leader copy and predict it to ``now`` (module level: algorithms must pickle)."""
    adopted = _adopt(s, view, now, ("x0", "u0", "du0"))
    if adopted is None:
        return {}
    tau, c, new = adopted
    new["x0p"] = c["x0r"] + c["u0r"] * tau + 0.5 * c["du0r"] * tau**2
    return new


def refresh_second(s: Mapping[str, Array], view: Mapping[str, NeighbourEntry], now: float, p: Params) -> State:
    adopted = _adopt(s, view, now, ("x0", "v0", "u0", "du0"))
    if adopted is None:
        return {}
    tau, c, new = adopted
    new["v0p"] = c["v0r"] + c["u0r"] * tau + 0.5 * c["du0r"] * tau**2
    new["x0p"] = c["x0r"] + c["v0r"] * tau + 0.5 * c["u0r"] * tau**2 + c["du0r"] * tau**3 / 6
    return new


def observe(s: Mapping[str, Array], leader: Leader, b: Any, p: Params) -> State:
    return {k: s[k] for k in ("x0r", "v0r", "u0r", "du0r", "t0r", "heard") if k in s} | {"x0_hat": s["x0p"]}


def _held(s: Mapping[str, Array], names: tuple[str, ...]) -> State:
    return {k: np.zeros_like(s[k]) for k in names}


def rhs_first(s: Mapping[str, Array], obs: Mapping[str, Array], nbr: Mapping[str, Array], leader: Leader, b: Any,
              p: Params) -> tuple[State, Array]:
    u = -p.k1 * (s["x"] - s["x0p"]) + s["u0p"]
    ds = {"x": u, "x0p": s["u0p"], "u0p": s["du0r"], **_held(s, ("x0r", "u0r", "du0r", "t0r", "heard"))}
    return ds, u


def rhs_second(s: Mapping[str, Array], obs: Mapping[str, Array], nbr: Mapping[str, Array], leader: Leader, b: Any,
               p: Params) -> tuple[State, Array]:
    u = -p.k1 * (s["x"] - s["x0p"]) - p.k2 * (s["v"] - s["v0p"]) + s["u0p"]
    ds = {"x": s["v"], "v": u, "x0p": s["v0p"], "v0p": s["u0p"], "u0p": s["du0r"],
          **_held(s, ("x0r", "v0r", "u0r", "du0r", "t0r", "heard"))}
    return ds, u


LEADER_RELAY_FIRST_ORDER = Algorithm(
    "leader-relay", 1, leader_fields=("x0", "u0", "du0"), shared=("x0r", "u0r", "du0r", "t0r", "heard"),
    observer_states=("x0p", "u0p", "x0r", "u0r", "du0r", "t0r", "heard"), observe=observe, rhs=rhs_first,
    refresh=refresh_first, estimates={"x0_hat": "x0"}, recorded=("x", "u", "x0_hat", "t0r"),
    summary="NOT the paper's: relays the freshest leader copy by time stamp and predicts it (shared clock)")

LEADER_RELAY_SECOND_ORDER = Algorithm(
    "leader-relay-second-order", 2, leader_fields=("x0", "v0", "u0", "du0"),
    shared=("x0r", "v0r", "u0r", "du0r", "t0r", "heard"),
    observer_states=("x0p", "v0p", "u0p", "x0r", "v0r", "u0r", "du0r", "t0r", "heard"), observe=observe,
    rhs=rhs_second, refresh=refresh_second, estimates={"x0_hat": "x0"}, recorded=("x", "v", "u", "x0_hat", "t0r"),
    summary="NOT the paper's: relayed, predicted leader copy (shared clock), measured own velocity")

ALGORITHMS = (LEADER_RELAY_FIRST_ORDER, LEADER_RELAY_SECOND_ORDER)
