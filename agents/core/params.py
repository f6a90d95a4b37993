"""Gains of the paper's algorithms and the opt-in remedies for the discrete-time growth of ``d_i``.

In continuous time ``d_i`` converges (Lemma ``u0-analysis``). In discrete time the sliding variable
``s_i`` never reaches exactly 0, so ``d_i' = tau_i |s_i|`` keeps growing. Remedies, all off by default:

``dead_zone``      ``d_i' = tau_i |s_i|`` only while ``|s_i| > width``
``leakage``        ``d_i' = tau_i (|s_i| - leak d_i)`` (sigma-modification)
``boundary_layer`` ``sgn(s_i)`` replaced by ``sat(s_i / width)``
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any, ClassVar

import numpy as np

__all__ = ["REMEDIES", "Params", "Remedy", "adaptive_gain_rate", "switching"]

REMEDIES = ("none", "dead_zone", "leakage", "boundary_layer")


@dataclass(frozen=True)
class Remedy:
    """A named fix for the growth of ``d_i``; ``kind = "none"`` runs the equations as printed."""

    kind: str = "none"
    width: float = 0.0  # dead-zone half width, or boundary-layer width
    leak: float = 0.0  # leakage rate

    def __post_init__(self) -> None:
        if self.kind not in REMEDIES:
            raise ValueError(f"remedy kind {self.kind!r} is unknown; choose one of {list(REMEDIES)}")
        if self.kind in ("dead_zone", "boundary_layer") and not self.width > 0:
            raise ValueError(f"remedy {self.kind!r} needs width > 0, got {self.width}")
        if self.kind == "leakage" and not self.leak > 0:
            raise ValueError(f"remedy 'leakage' needs leak > 0, got {self.leak}")


@dataclass(frozen=True)
class Params:
    """Gains (the paper's names). ``tau`` may be a scalar or one value per follower.

    ``k2`` is used by the second-order algorithms only. ``d0`` is ``d_i(0)`` (not given in the paper).
    ``extra`` holds an algorithm's own parameters (:attr:`Algorithm.parameters`), by name.
    """

    COMMON: ClassVar[tuple[str, ...]] = ("k1", "k2", "l", "c", "tau", "d0", "remedy")

    k1: float = 1.0
    k2: float = 2.0
    l: float = 1.0
    c: float = 0.5
    tau: Any = 1.0  # float, or ndarray of shape (N, 1) in the reference simulator
    d0: float = 0.0
    remedy: Remedy = field(default_factory=Remedy)
    extra: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "extra", dict(self.extra))  # a copy (a mappingproxy would not pickle)
        for name in ("k1", "k2", "l", "c"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"gain {name} must be > 0 (the theorems need it), got {value}")
        tau = np.asarray(self.tau, dtype=float)
        if not (np.all(np.isfinite(tau)) and np.all(tau > 0)):
            raise ValueError(f"tau must be > 0 for every follower, got {tau.tolist()}")
        if not (np.isfinite(self.d0) and self.d0 >= 0):
            raise ValueError(f"d0 = d_i(0) must be >= 0, got {self.d0}")

    def for_follower(self, i: int) -> Params:
        """The parameters seen by follower ``i`` (its own ``tau_i``)."""
        tau = np.asarray(self.tau, dtype=float)
        return self if tau.ndim == 0 else Params(**{**self.__dict__, "tau": float(tau.ravel()[i])})

    def to_dict(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["remedy"], out["extra"] = asdict(self.remedy), dict(self.extra)
        out["tau"] = np.asarray(self.tau, dtype=float).ravel().tolist() if np.ndim(self.tau) else self.tau
        return out


def switching(s: np.ndarray, p: Params) -> np.ndarray:
    """``sgn(s)``, or ``sat(s / width)`` under the boundary-layer remedy."""
    if p.remedy.kind == "boundary_layer":
        return np.clip(s / p.remedy.width, -1.0, 1.0)
    return np.sign(s)


def adaptive_gain_rate(s: np.ndarray, d: np.ndarray, p: Params) -> np.ndarray:
    """``d_i' = tau_i |s_i|`` (eq. ``adaptive-gain``), with the dead-zone or leakage remedy if chosen."""
    rate = p.tau * np.abs(s)
    if p.remedy.kind == "dead_zone":
        return np.where(np.abs(s) > p.remedy.width, rate, 0.0)
    if p.remedy.kind == "leakage":
        return rate - p.tau * p.remedy.leak * d
    return rate
