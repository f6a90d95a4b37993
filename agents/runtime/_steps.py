"""How an agent integrates the time since its last tick: bounded steps, late ticks split into sub-steps.

An agent steps over the time that really elapsed since its previous tick. On time that is one period, give or
take the tick jitter (``< 1`` period) — at most :data:`LATE_AFTER` periods. A tick that comes later (the
agent was paused, descheduled, or its loop skipped slots) is split into ``ceil(elapsed / period)`` equal
sub-steps, each at most one nominal period, with the inputs of the previous tick held: the follower does what
it would have done had it ticked on time and heard nothing new. One Euler step over seconds would leave the
region where the step is accurate (a 10 s step took ``x`` from 1.28 to 8.57 on the paper's scenario).
"""

from __future__ import annotations

import math

__all__ = ["LATE_AFTER", "substeps"]

LATE_AFTER = 2.0  # periods: the longest step taken in one piece (an on-time tick with jitter < 1 is shorter)


def substeps(elapsed: float, period: float | None) -> tuple[int, float]:
    """``(n, h)``: integrate ``elapsed`` s as ``n`` steps of ``h``. ``period`` None: one step, unbounded."""
    if period is None or elapsed <= LATE_AFTER * period * (1 + 1e-9):
        return 1, elapsed
    n = math.ceil(elapsed / period - 1e-9)
    return n, elapsed / n
