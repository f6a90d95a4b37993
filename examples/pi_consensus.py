"""A third-party algorithm in one module: consensus tracking with integral action (first order).

    e_i  = sum_j a_ij (x_i - x_j) + b_i (x_i - x0)      (the disagreement the baseline feeds back)
    w_i' = e_i                                          (integral of the disagreement)
    u_i  = -k1 e_i - ki w_i

Against a leader moving at constant velocity the plain consensus baseline (``consensus-first-order``) trails
at a fixed lag; the integral term removes it. Name it in a scenario as ``algorithm =
"pi_consensus:PI_CONSENSUS"`` (with this folder on ``PYTHONPATH``), or register it under the
``lftrack.algorithms`` entry point of your own package.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lftrack.agents.core.algorithm import Algorithm
from lftrack.agents.core.profiles import Profile


def observe(s, leader, b, p):
    return {"x": s["x"]}  # what the neighbours need: the position


def rhs(s, obs, nbr, leader, b, p):
    e = nbr["x"] + b * (s["x"] - leader["x0"])  # nbr["x"] = sum_j a_ij (x_i - x_j), given by lftrack
    u = -p.k1 * e - p.extra["ki"] * s["w"]
    return {"x": u, "w": e}, u


PI_CONSENSUS = Algorithm(
    "pi-consensus", order=1, leader_fields=("x0",), shared=("x",), observer_states=("w",),
    observe=observe, rhs=rhs, parameters={"ki": 0.5},
    summary="consensus tracking with integral action (an example plug-in)")


@dataclass(frozen=True)
class Triangle(Profile):
    """A leader input plug-in: a triangle wave of ``amplitude`` and ``period`` (``kind = "pi_consensus:Triangle"``)."""

    amplitude: float = 1.0
    period: float = 10.0

    def value(self, t):
        phase = np.mod(np.asarray(t, dtype=float) / self.period, 1.0)
        return self.amplitude * (4.0 * np.abs(phase - 0.5) - 1.0)

    def rate(self, t):
        phase = np.mod(np.asarray(t, dtype=float) / self.period, 1.0)
        return self.amplitude * 4.0 / self.period * np.sign(phase - 0.5)
