"""The leader: ``x0' = u0(t)`` (first order) or ``x0' = v0, v0' = u0(t)`` (second order)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from lftrack.agents.core.profiles import Profile

__all__ = ["LeaderModel"]


@dataclass(frozen=True)
class LeaderModel:
    """Leader dynamics with one input profile per position component.

    Attributes
    ----------
    order : 1 or 2
    profiles : one :class:`Profile` per component, length ``dim``
    x0, v0 : initial position and velocity, shape ``(dim,)``
    """

    order: int
    profiles: tuple[Profile, ...]
    x0: np.ndarray
    v0: np.ndarray

    @classmethod
    def build(cls, order: int, profiles: Sequence[Profile], x0: Sequence[float],
              v0: Sequence[float] | None = None) -> LeaderModel:
        dim = len(profiles)
        x = np.asarray(x0, dtype=float).reshape(dim)
        v = np.zeros(dim) if v0 is None else np.asarray(v0, dtype=float).reshape(dim)
        return cls(order, tuple(profiles), x, v)

    @property
    def dim(self) -> int:
        return len(self.profiles)

    def u0(self, t: float) -> np.ndarray:
        """``u0(t)``, shape ``(dim,)``."""
        return np.array([float(p.value(t)) for p in self.profiles])

    def u0_rate(self, t: float) -> np.ndarray:
        """``du0/dt``, shape ``(dim,)``."""
        return np.array([float(p.rate(t)) for p in self.profiles])

    def initial_state(self) -> dict[str, np.ndarray]:
        s = {"x": self.x0.copy()}
        if self.order == 2:
            s["v"] = self.v0.copy()
        return s

    def u0_table(self, times: np.ndarray) -> np.ndarray:
        """``u0`` at many times at once, shape ``(len(times), dim)``."""
        return np.stack([np.asarray(p.value(times), dtype=float) for p in self.profiles], axis=-1)

    def euler_track(self, t: np.ndarray, *, with_du0: bool = False) -> dict[str, np.ndarray]:
        """:meth:`view` at every tick ``t`` ``(K,)`` of a leader taking one explicit Euler step per tick, as an
        agent's leader core does on time: ``s_k = s_{k-1} + (t_k - t_{k-1}) rhs(s_{k-1}, u0(t_{k-1}))``.

        All ticks at once: the steps are summed in order (``cumsum``), one pass per state level (``v`` before
        the ``x`` it drives), so each value is the same sum of the same terms. Shapes ``(K, dim)``."""
        u0 = self.u0_table(t)
        h = np.diff(t)[:, None]
        start = self.initial_state()
        s = {q: np.broadcast_to(v, u0.shape) for q, v in start.items()}
        for _ in range(self.order):  # rhs is triangular: pass j gets the j-th state level right
            rate = self.rhs(s, u0)
            s = {q: np.cumsum(np.concatenate([start[q][None], h * rate[q][:-1]]), axis=0) for q in start}
        du0 = np.stack([np.asarray(p.rate(t), dtype=float) for p in self.profiles], axis=-1) if with_du0 else None
        return self.view(s, u0, du0)

    def rhs(self, s: Mapping[str, np.ndarray], u0: np.ndarray) -> dict[str, np.ndarray]:
        """Leader dynamics driven by its input ``u0`` (shape ``(dim,)``)."""
        return {"x": u0} if self.order == 1 else {"x": s["v"], "v": u0}

    def view(self, s: Mapping[str, np.ndarray], u0: np.ndarray, du0: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """What the leader can send: ``x0``, ``u0``, its velocity ``v0`` (``= u0`` in first order) and ``du0``
        (``du0/dt``, zero unless given)."""
        return {"x0": s["x"], "u0": u0, "v0": s["v"] if self.order == 2 else u0,
                "du0": np.zeros_like(u0) if du0 is None else du0}
