r"""Discrete steps of the sliding-mode input observers: the implicit (proximal) treatment of ``sgn``.

Explicit Euler evaluates ``sgn(s_i)`` at the start of a step, so the sliding variable ``s_i`` overshoots the
surface ``s_i = 0`` by about ``h d_i`` every step and chatters around it; ``|s_i|`` never reaches 0 and the
adaptive gain ``d_i' = tau_i |s_i|`` (eq. ``adaptive-gain``) grows for ever (about ``2.1 dt`` per second on the
paper's scenario). The implicit step evaluates the *set-valued* sign at the end of the step instead.

Take one observer state ``q`` of follower ``i`` (``z_i`` of eq. ``u0-estimation-first``, ``u0_hat_i`` of eq.
``u0-estimation-second``) with

.. math::  q' = f - g\,d\,\mathrm{sgn}(s), \qquad s = \kappa\,q + \text{(terms held over the step)},

where ``f`` is the smooth part of ``q'``, ``g`` the gain in front of the switching term (1 in the paper),
and ``kappa = ds/dq >= 0`` the self-coefficient of the sliding variable with the neighbours' and the leader's
values held. One step of length ``h``, with ``sigma`` the sign at the new point,

.. math::  q^+ = q + h (f - g d \sigma), \qquad s^+ = s_\mathrm{pred} - h g d \kappa\,\sigma,
           \qquad s_\mathrm{pred} = s + h \kappa f, \qquad \sigma \in \mathrm{Sgn}(s^+).

The right-hand side decreases in ``sigma`` (``h g d kappa >= 0``), so there is exactly one solution:

.. math::  \sigma = \mathrm{clip}\big(s_\mathrm{pred} / (h g d \kappa), -1, 1\big).

If ``|s_pred| <= h g d kappa`` (the step is wide enough) ``s^+ = 0``: the step lands exactly on the
sliding surface; otherwise ``sigma = sgn(s_pred)``, the explicit step's sign. Under the boundary-layer remedy
(``sat(s / w)`` instead of ``sgn``) the same argument gives ``sigma = clip(s_pred / (h g d kappa + w), -1, 1)``.
The adaptive gain then integrates ``tau_i |s^+|``: it stops growing while the agent slides.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from lftrack.agents.core.params import Params

__all__ = ["DEFAULT_DISCRETIZATION", "DISCRETIZATIONS", "Step", "implicit_switching"]

DISCRETIZATIONS = ("explicit", "implicit")
DEFAULT_DISCRETIZATION = "explicit"  # as printed; "implicit" is opt-in (BENCHMARKS.md, "Long runs": why)


@dataclass(frozen=True)
class Step:
    """One discrete step as an algorithm's ``discrete_step`` sees it.

    ``degree`` is ``sum_j a_ij`` over the neighbours whose values are in ``nbr`` (the neighbours heard, in an
    agent), so ``d nbr[q] / d q_i = degree``: a float in an agent, shape ``(N, 1)`` in the reference simulator.
    """

    h: float  # step length, simulated s
    degree: Any


def implicit_switching(sliding: np.ndarray, rate: np.ndarray, coeff: Any, d: np.ndarray, h: float, p: Params,
                       gain: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """``(sigma, s_end)``: the set-valued ``sgn`` at the end of a step of length ``h``, and ``s`` there.

    ``sliding`` is ``s`` now, ``rate`` the smooth part ``f`` of the observer state's derivative, ``coeff``
    ``kappa = ds/dq``, ``d`` the adaptive gain, ``gain`` the ``g`` in front of ``d sgn(s)`` (see the module
    docstring). Where the width ``h g d kappa`` (plus a boundary layer) is 0 — ``d = 0``, or an agent that
    hears nobody — the sign is the explicit ``sgn(s_pred)`` and ``s_end = s_pred``. Shapes broadcast.
    """
    s_pred = sliding + h * coeff * rate
    width = h * gain * d * coeff
    layer = p.remedy.width if p.remedy.kind == "boundary_layer" else 0.0
    # the usual case, kept cheap: an agent ticks this on vectors of length dim. The general form below equals it
    # where it applies, and is what a traced width takes (the batched engine's compiled tick)
    if isinstance(width, np.ndarray) and (width > 0).all():
        sigma = np.minimum(np.maximum(s_pred / (width + layer), -1.0), 1.0)
    else:  # d = 0, nobody heard, or a negative d (a leakage overshoot has no implicit solution): explicit sgn
        denom = np.maximum(width, 0.0) + layer
        ok = denom > 0
        sigma = np.where(ok, np.minimum(np.maximum(s_pred / np.where(ok, denom, 1.0), -1.0), 1.0), np.sign(s_pred))
    return sigma, s_pred - width * sigma
