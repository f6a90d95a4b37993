"""A :class:`~lftrack.scenarios.loader.Scenario` back to the table the loader reads (JSON/TOML-ready).

So a scenario built or changed in Python reaches real agent processes: the launcher writes
:func:`scenario_spec` to the run directory and every agent loads that file.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from lftrack.agents.core.algorithms import reference_of
from lftrack.agents.core.profiles import profile_to_spec
from lftrack.scenarios._network import network_spec

if TYPE_CHECKING:
    from lftrack.scenarios.loader import Scenario

__all__ = ["scenario_spec"]


def _rows(leader: np.ndarray, followers: np.ndarray) -> list[Any]:
    rows = np.vstack([leader.reshape(1, -1), followers])
    return rows[:, 0].tolist() if rows.shape[1] == 1 else rows.tolist()


def scenario_spec(scenario: Scenario) -> dict[str, Any]:
    """The scenario as a table :func:`~lftrack.scenarios.parse` turns into an equal scenario."""
    g, p, rt, sim = scenario.graph, scenario.params, scenario.runtime, scenario.simulation
    params: dict[str, Any] = {"k1": p.k1, "k2": p.k2, "l": p.l, "c": p.c, "d0": p.d0, **p.extra,
                              "tau": np.asarray(p.tau, dtype=float).ravel().tolist() if np.ndim(p.tau) else p.tau}
    if p.remedy.kind != "none":
        params["remedy"] = {"kind": p.remedy.kind, "width": p.remedy.width, "leak": p.remedy.leak}
    runtime: dict[str, Any] = {"rate_hz": rt.rate_hz, "rates": dict(rt.rates), "jitter": rt.jitter, "speed": rt.speed,
                               "discretization": rt.discretization}
    if rt.max_age is not None:
        runtime["max_age"] = rt.max_age
    runtime["max_future"] = rt.max_future
    if rt.plausible is not None:
        runtime["plausible"] = rt.plausible
    profiles = [profile_to_spec(pr) for pr in scenario.leader.profiles]
    spec: dict[str, Any] = {
        "name": scenario.name,
        "description": scenario.description,
        "algorithm": reference_of(scenario.algorithm),
        "duration": scenario.duration,
        "dim": scenario.dim,
        "graph": {"followers": g.n, "edges": [[i + 1, j + 1, w] for i, j, w in g.edges],
                  "leader_weights": g.b.tolist()},
        "params": params,
        "leader": {"input": profiles[0] if scenario.dim == 1 else profiles},
        "initial": {"x": _rows(scenario.leader.x0, scenario.x_init)},
        "simulation": {"dt": sim.dt, "method": sim.method, "record_dt": sim.record_dt},
        "runtime": runtime,
        "network": network_spec(scenario.faults),
        "assumed": dict(scenario.assumed),
    }
    if scenario.v_init is not None:
        spec["initial"]["v"] = _rows(scenario.leader.v0, scenario.v_init)
    return spec
