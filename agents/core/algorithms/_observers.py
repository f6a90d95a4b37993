"""Terms shared by the paper's observers (first and second order)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from lftrack.agents.core.algorithm import Array, Leader, State
from lftrack.agents.core.params import Params

__all__ = ["position_observer", "rebase_z"]


def position_observer(s: Mapping[str, Array], x0_rate: Array, nbr: Mapping[str, Array], leader: Leader, b: Any,
                      p: Params) -> Array:
    """``x0_hat_i'`` of eq. ``postion-filter-first`` / ``postion-filter-second``.

    ``-c [sum_j a_ij (x0h_i - x0h_j) + b_i (x0h_i - x0)] + rate``, with ``rate`` the estimate of the leader's
    velocity (``u0_hat_i`` in first order, ``v0_hat_i`` in second order). Shapes ``(dim,)`` or ``(N, dim)``.
    """
    return -p.c * (nbr["x0_hat"] + b * (s["x0_hat"] - leader["x0"])) + x0_rate


def rebase_z(s: Mapping[str, Array], leader_old: Leader, b_old: Any, leader_new: Leader, b_new: Any,
             p: Params) -> State:
    """``z_i`` absorbs a change of the leader values in use, so ``z_i + b_i l x0`` does not jump.

    That sum is ``u0_hat_i`` in eq. ``u0-estimation-first`` (and ``u0-estimation-zero-first``) and
    ``v0_hat_i`` in eq. ``v0-estimation``. When a follower first hears, loses or hears again its leader,
    ``b_i`` in use switches between 0 and ``b_i``; ``z_i += l (b_old x0_old - b_new x0_new)`` keeps the
    estimate where it was, and the observer's own dynamics take it from there.
    """
    return {**s, "z": s["z"] + p.l * (b_old * leader_old["x0"] - b_new * leader_new["x0"])}
