"""Terms shared by the paper's observers (first and second order)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from lftrack.agents.core.algorithm import Array, Leader
from lftrack.agents.core.params import Params

__all__ = ["position_observer"]


def position_observer(s: Mapping[str, Array], x0_rate: Array, nbr: Mapping[str, Array], leader: Leader, b: Any,
                      p: Params) -> Array:
    """``x0_hat_i'`` of eq. ``postion-filter-first`` / ``postion-filter-second``.

    ``-c [sum_j a_ij (x0h_i - x0h_j) + b_i (x0h_i - x0)] + rate``, with ``rate`` the estimate of the leader's
    velocity (``u0_hat_i`` in first order, ``v0_hat_i`` in second order). Shapes ``(dim,)`` or ``(N, dim)``.
    """
    return -p.c * (nbr["x0_hat"] + b * (s["x0_hat"] - leader["x0"])) + x0_rate
