"""The sweep's confidence interval: it covers the true mean as often as it claims (synthetic, fixed seeds)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from lftrack.agents.analysis.intervals import mean_interval

REPEATS = 2000


def _coverage(draw, true_mean: float, n: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    hits = 0
    for _ in range(REPEATS):
        iv = mean_interval(draw(rng, n).tolist())
        hits += iv.lo <= true_mean <= iv.hi
    return hits / REPEATS


def _binomial_band(p: float = 0.95, level: float = 0.999) -> tuple[float, float]:
    lo, hi = stats.binom.interval(level, REPEATS, p)
    return lo / REPEATS, hi / REPEATS


@pytest.mark.parametrize("n", [5, 20])
def test_t_interval_covers_a_known_mean_95_percent_of_the_time(n: int) -> None:
    """Normal samples with mean 3: ~95 % of 2000 intervals hold 3 (within a 99.9 % binomial band)."""
    lo, hi = _binomial_band()
    cover = _coverage(lambda rng, k: rng.normal(3.0, 0.7, k), 3.0, n, seed=n)
    assert lo <= cover <= hi, cover


def test_a_skewed_metric_of_20_seeds_is_still_covered_nearly_95_percent() -> None:
    """Tail errors are positive and skewed: exponential samples (mean 0.4), 20 per cell; the t interval is
    approximate there, so the band is wider (91-98 %)."""
    cover = _coverage(lambda rng, k: rng.exponential(0.4, k), 0.4, 20, seed=7)
    assert 0.91 <= cover <= 0.98, cover


def test_wrong_interval_would_be_caught() -> None:
    """The check can fail: a z interval with 3 samples covers clearly less than 95 %."""
    rng = np.random.default_rng(1)
    hits = 0
    for _ in range(REPEATS):
        y = rng.normal(0.0, 1.0, 3)
        half = 1.96 * y.std(ddof=1) / math.sqrt(3)
        hits += abs(y.mean()) <= half
    assert hits / REPEATS < _binomial_band()[0]


def test_undefined_cases() -> None:
    assert mean_interval([]).mean is None
    one = mean_interval([2.0])
    assert one.mean == 2.0 and one.lo is None and one.hi is None and one.n == 1
    assert mean_interval([1.0, None]).mean is None
    assert mean_interval([1.0, math.inf]).mean is None
    iv = mean_interval([1.0, 3.0])
    assert iv.lo < 2.0 < iv.hi and iv.hi - 2.0 == pytest.approx(stats.t.ppf(0.975, 1) * math.sqrt(2) / math.sqrt(2))
    with pytest.raises(ValueError, match="level"):
        mean_interval([1.0, 2.0], level=1.5)
