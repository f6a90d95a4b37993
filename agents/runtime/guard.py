"""What an agent accepts from a well-formed, envelope-checked message: bounded stamps and plausible values.

Decoding (:func:`lftrack.transport.wire.decode`) and the envelope check make sure a message is well formed and
addressed to this agent by one of its in-neighbours. Without authentication (see the README's threat model)
anyone on the network can still send one, so :class:`MessageGuard` bounds what a single forged message can do:

- **future**: a stamp more than ``max_future`` simulated seconds ahead of the receiver's clock is refused. The
  mailbox keeps the newest stamp per sender, so without this bound one message stamped ``1e300`` would make
  every genuine message of that sender look stale for the rest of the run (and ``max_age`` would not help: its
  age is negative). The bound is in simulated seconds: with ``speed`` s, clocks of different machines must agree
  within ``max_future / speed`` wall seconds; the scenario's own clock offsets (``[network.clock_offset]``) are
  added to it.
- **implausible**: a value with a component beyond ``bound`` is refused, so that one packet (``x0 = 1.7e308``
  is finite) cannot overflow a follower's arithmetic and stop it. The bound is ``[runtime] plausible``, or
  :func:`plausible_bound` derived from the scenario.

Both raise :class:`~lftrack.transport.errors.WireError`, which the shell counts by reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from lftrack.transport.errors import WireError
from lftrack.transport.wire import Message

if TYPE_CHECKING:
    from lftrack.scenarios import Scenario
    from lftrack.transport.faults import FaultModel

__all__ = ["DEFAULT_BOUND", "DEFAULT_MAX_FUTURE", "PLAUSIBLE_FACTOR", "MessageGuard", "guard_for", "plausible_bound"]

DEFAULT_MAX_FUTURE = 1.0  # simulated s (the [runtime] max_future default)
DEFAULT_BOUND = 1e9  # a shell built without a scenario: far from any overflow, far beyond any shipped scenario
PLAUSIBLE_FACTOR = 10.0  # the derived bound: this many times the scenario's scale (see plausible_bound)
_GRID = 4000  # samples of the leader's trajectory over the run


@dataclass(frozen=True, slots=True)
class MessageGuard:
    """Refuses stamps more than ``max_future`` ahead of the receiver's clock and values beyond ``bound``."""

    max_future: float = DEFAULT_MAX_FUTURE  # simulated s
    bound: float = DEFAULT_BOUND  # on the absolute value of every component of every field

    def __post_init__(self) -> None:
        for name in ("max_future", "bound"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0 or math.isnan(value):
                raise ValueError(f"MessageGuard.{name} must be a number > 0, got {value!r}")

    def check(self, msg: Message, now: float) -> None:
        """Raise ``WireError("future" | "implausible")`` unless ``msg``, received at ``now``, is acceptable."""
        if msg.stamp > now + self.max_future:
            raise WireError("future", f"{msg.src} stamped {msg.stamp:.6g} s, {msg.stamp - now:.3g} s ahead of this "
                            f"agent's clock ({now:.6g} s); at most {self.max_future:g} s ([runtime] max_future)")
        bound = self.bound
        for name, values in msg.fields.items():
            for value in values.tolist():
                if not -bound <= value <= bound:
                    raise WireError("implausible", f"{msg.src} sent {name} = {value:.6g}, beyond the plausibility "
                                    f"bound {bound:.6g} ([runtime] plausible)")


def plausible_bound(scenario: Scenario, duration: float | None = None) -> float:
    """``[runtime] plausible``, or :data:`PLAUSIBLE_FACTOR` times the scenario's scale.

    The scale is the largest initial position or velocity (any agent, any component) plus the leader's reach over
    ``duration`` (default the scenario's): the largest of ``|x0(t) - x0(0)|``, ``|v0(t)|`` and ``|u0(t)|``,
    from its input profile integrated on a grid. At least 1. Every exchanged estimate (positions, velocities and
    inputs of the leader, as the followers estimate them) stays within a few times that scale in a working run.
    """
    if scenario.runtime.plausible is not None:
        return scenario.runtime.plausible
    leader = scenario.leader
    t = np.linspace(0.0, duration or scenario.duration, _GRID)
    dt = t[1] - t[0]
    u0 = leader.u0_table(t)  # (grid, dim)

    def integral(rate: np.ndarray, start: np.ndarray) -> np.ndarray:
        steps = 0.5 * (rate[1:] + rate[:-1]) * dt
        return start + np.vstack([np.zeros((1, rate.shape[1])), np.cumsum(steps, axis=0)])

    v0 = u0 if leader.order == 1 else integral(u0, leader.v0)
    x0 = integral(v0, leader.x0)
    initial = [scenario.x_init, leader.x0, leader.v0] + ([] if scenario.v_init is None else [scenario.v_init])
    spread = max(float(np.max(np.abs(a))) for a in initial)
    reach = max(float(np.max(np.abs(x0 - leader.x0))), float(np.max(np.abs(v0))), float(np.max(np.abs(u0))))
    return PLAUSIBLE_FACTOR * max(spread + reach, 1.0)


def guard_for(scenario: Scenario, duration: float | None = None, faults: FaultModel | None = None) -> MessageGuard:
    """The guard of every agent of ``scenario``: ``[runtime] max_future`` plus the spread of the clock offsets of
    ``faults`` (default the scenario's ``[network]``), and :func:`plausible_bound` over ``duration``."""
    model = scenario.faults if faults is None else faults
    offsets = [model.clock_offset(a) for a in scenario.agent_ids]
    return MessageGuard(scenario.runtime.max_future + max(offsets) - min(offsets),
                        plausible_bound(scenario, duration))
