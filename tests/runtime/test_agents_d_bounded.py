"""With the implicit step the agents' adaptive gains stop growing, in virtual time (real cores, codec, delays).

Measured (paper first order, 100 Hz, bench/long_runs.py): as printed max d_i is 1.51 at 60 s and grows about
2.1 dt per second; with the implicit step 0.599 at 60 s, 0.619 at 300 s, 0.622 at 600 s.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from lftrack import scenarios
from lftrack.agents.runtime.results import merge_run
from lftrack.agents.runtime.virtual import simulate_virtual
from lftrack.transport.faults import FaultModel


def test_implicit_agents_keep_d_bounded_and_track() -> None:
    sc = scenarios.load("paper-first-order")
    sc = dataclasses.replace(sc, runtime=dataclasses.replace(sc.runtime, rate_hz=100.0, discretization="implicit"))
    run = simulate_virtual(sc, duration=120.0, faults=FaultModel.none(), progress=False)
    ts = merge_run(sc, run.records, 120.0)
    d = np.nanmax(ts["d"], axis=(1, 2))
    at = {t: float(d[np.argmin(np.abs(ts["t"] - t))]) for t in (60.0, 120.0)}
    assert at[120.0] <= 1.03 * at[60.0] and at[120.0] < 1.0
    err = np.abs(ts["x"][:, :, 0] - ts["x0"][:, None, 0])
    assert np.nanmax(err[ts["t"] >= 100.0]) < 0.45  # no worse than the first minute's tail (0.40)
