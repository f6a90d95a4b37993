"""The implicit step is a discretization of the same equations, and the one whose adaptive gain converges.

Measured (reference Euler, paper first order): over 5 s the implicit and the explicit runs differ by
0.020 / 0.0056 / 0.0014 in x at dt = 10 / 2.5 / 0.625 ms, each O(dt) from RK4 at 0.25 ms. Over 300 s at
10 ms, as printed max d_i is 1.41 at 60 s, 3.33 at 100 s and 249 at 300 s (tail error 1.78); with the
implicit step 0.60, 0.61 and 0.63 (tail error 0.19). Second order: the same d (with l = 1 its u0 observer is
the first-order one), tail error 3.11 explicit, 0.30 implicit.
"""

from __future__ import annotations

from itertools import pairwise

import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.core.reference import simulate

DTS = (1e-2, 2.5e-3, 6.25e-4)  # each a divisor of the 10 ms record grid


def _max_diff(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> float:
    return max(float(np.abs(a[k] - b[k]).max()) for k in ("x", "u0_hat", "x0_hat", "d"))


@pytest.mark.parametrize("name", ["paper-first-order", "paper-second-order"])
def test_implicit_and_explicit_converge_to_the_same_solution(name: str) -> None:
    problem = scenarios.load(name).problem()
    ref = simulate(problem, duration=5.0, dt=2.5e-4, method="rk4", record_dt=0.01)
    gaps, errors = [], []
    for dt in DTS:
        ex, im = (simulate(problem, duration=5.0, dt=dt, method="euler", record_dt=0.01, discretization=d)
                  for d in ("explicit", "implicit"))
        gaps.append(_max_diff(ex, im))
        errors.append(max(_max_diff(ex, ref), _max_diff(im, ref)))
    assert all(later < 0.4 * earlier for earlier, later in pairwise(gaps))  # O(dt): 4x -> ~4x
    assert all(later < 0.4 * earlier for earlier, later in pairwise(errors))
    assert gaps[-1] < 0.02 and errors[-1] < 0.02


def _d_max(name: str, discretization: str) -> tuple[float, float]:
    ts = simulate(scenarios.load(name).problem(), duration=300.0, dt=0.01, method="euler", record_dt=1.0,
                  discretization=discretization)
    d = ts["d"].max(axis=(1, 2))
    return float(d[100]), float(d[300])


@pytest.mark.parametrize("name", ["paper-first-order", "paper-second-order"])
def test_with_the_implicit_step_d_converges(name: str) -> None:
    d100, d300 = _d_max(name, "implicit")
    assert d300 <= 1.05 * d100 and d300 < 1.0  # bounded, above the rate bound sup|du0/dt| needs ...
    e100, e300 = _d_max(name, "explicit")
    assert e300 > 1.5 * e100  # ... while as printed it keeps growing


def test_rk4_is_always_the_printed_form() -> None:
    with pytest.raises(ValueError, match="Euler step"):
        simulate(scenarios.load("paper-first-order").problem(), duration=1.0, dt=0.01, method="rk4",
                 discretization="implicit")
    with pytest.raises(ValueError, match="discretization must be one of"):
        simulate(scenarios.load("paper-first-order").problem(), duration=1.0, dt=0.01, method="euler",
                 discretization="semi")
