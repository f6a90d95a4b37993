r"""Mean and 95 % confidence interval of a metric over the seeds of a sweep cell: the one place it is computed.

Student's t interval for the mean of ``n`` independent runs:

.. math::  \bar y \pm t_{1 - \alpha/2,\, n - 1}\, s / \sqrt{n}

with ``s`` the sample standard deviation. It assumes the runs are independent draws (different seeds) and is
exact for normal samples; for the tail errors of a sweep (sums over many ticks) it is the usual choice, and
``tests/analysis/test_intervals.py`` checks its coverage on a synthetic case. With one run there is no interval
(``lo = hi = None``); a cell where a run diverged has no mean either (the sweep marks it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from scipy import stats

__all__ = ["LEVEL", "Interval", "mean_interval"]

LEVEL = 0.95


class Interval(NamedTuple):
    """A cell's mean over ``n`` runs and its confidence interval (``None`` where undefined)."""

    mean: float | None
    lo: float | None
    hi: float | None
    n: int


def mean_interval(values: Sequence[float | None], level: float = LEVEL) -> Interval:
    """The mean of ``values`` and its t interval at ``level``; ``None``s when a value is missing or not finite."""
    if not 0 < level < 1:
        raise ValueError(f"confidence level must be in (0, 1), got {level}")
    n = len(values)
    if n == 0 or any(v is None or not math.isfinite(v) for v in values):
        return Interval(None, None, None, n)
    y = np.asarray(values, dtype=float)
    mean = float(y.mean())
    if n < 2:
        return Interval(mean, None, None, n)
    half = float(stats.t.ppf(0.5 + level / 2, n - 1) * y.std(ddof=1) / math.sqrt(n))
    return Interval(mean, mean - half, mean + half, n)
