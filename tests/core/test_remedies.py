"""The opt-in remedies for the discrete-time growth of d_i do what their names say, and cost what they cost.

Measured (paper first order, Euler, 5 ms, 120 s): as printed d grows 0.86 -> 1.60 from 60 s to 120 s;
dead zone (0.05) and leakage (0.1) hold it at 0.49 and 0.37. Both stop below sup|du0/dt| = 0.2 pi = 0.63,
the gain the sliding mode needs, so tracking gets worse (0.13 -> 0.32 and 0.80): a remedy trades d's
growth for steady error. The boundary layer only smooths sgn; |s| > 0 inside the layer still feeds d.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.core.params import Remedy
from lftrack.agents.core.reference import simulate


def _run(remedy: Remedy) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    s = scenarios.load("paper-first-order")
    s = dataclasses.replace(s, params=dataclasses.replace(s.params, remedy=remedy))
    ts = simulate(s.problem(), duration=120.0, dt=5e-3, method="euler", record_dt=0.1)
    err = np.abs(ts["x"][:, :, 0] - ts["x0"][:, None, 0]).max(axis=1)
    return ts["t"], ts["d"][:, :, 0].max(axis=1), err


def _at(t: np.ndarray, y: np.ndarray, when: float) -> float:
    return float(y[np.searchsorted(t, when)])


def test_as_printed_d_keeps_growing() -> None:
    t, d, _ = _run(Remedy())
    assert _at(t, d, 120.0) > 1.5 * _at(t, d, 60.0)


@pytest.mark.parametrize("remedy", [Remedy("dead_zone", width=0.05), Remedy("leakage", leak=0.1)],
                         ids=["dead_zone", "leakage"])
def test_dead_zone_and_leakage_bound_d(remedy: Remedy) -> None:
    t, d, err = _run(remedy)
    assert _at(t, d, 120.0) == pytest.approx(_at(t, d, 60.0), abs=0.01)  # flat: d has stopped growing
    assert _at(t, d, 120.0) < 0.2 * np.pi  # ... below the rate bound w, so the sliding mode is lost
    assert np.all(np.isfinite(err)) and err[t >= 100].max() > 0.2  # and tracking pays for it


def test_boundary_layer_does_not_stop_the_growth() -> None:
    t, d, _ = _run(Remedy("boundary_layer", width=0.05))
    assert _at(t, d, 120.0) > 1.2 * _at(t, d, 60.0)


def test_remedies_are_refused_without_their_parameter() -> None:
    for kind in ("dead_zone", "boundary_layer"):
        with pytest.raises(ValueError, match="width"):
            Remedy(kind)
    with pytest.raises(ValueError, match="leak"):
        Remedy("leakage")
