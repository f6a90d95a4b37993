"""``lftrack simulate``: the ideal-graph reference run of a scenario, written to a run directory."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from lftrack.agents.core.reference import simulate
from lftrack.agents.progress import Progress
from lftrack.agents.rundir import RunDir, scenario_record
from lftrack.scenarios import Scenario

__all__ = ["baseline_run", "baseline_scenario", "graph_record", "ideal_run", "run_meta", "simulate_to_dir"]


def graph_record(scenario: Scenario) -> dict[str, Any]:
    """The follower graph as plain data: ``followers``, 1-based ``edges`` ``[i, j, a_ij]``, ``leader_weights``."""
    g = scenario.graph
    return {"followers": g.n, "edges": [[i + 1, j + 1, w] for i, j, w in g.edges], "leader_weights": g.b.tolist()}


def run_meta(scenario: Scenario, *, dt: float, method: str, duration: float, kind: str) -> dict[str, Any]:
    return {"scenario": scenario.name, "algorithm": scenario.algorithm.name, "order": scenario.algorithm.order,
            "estimates": dict(scenario.algorithm.estimates), "recorded": list(scenario.algorithm.recorded),
            "followers": scenario.graph.ids, "dim": scenario.dim, "params": scenario.params.to_dict(),
            "assumed": scenario.assumed, "dt": dt, "method": method, "duration": duration, "kind": kind,
            "graph": graph_record(scenario)}


def baseline_scenario(scenario: Scenario) -> Scenario | None:
    """The scenario with the consensus baseline of its order (no input observer), or ``None`` when its algorithm
    is that baseline already (:func:`lftrack.agents.analysis.health.baseline_name`)."""
    from lftrack.agents.analysis.health import baseline_name
    from lftrack.agents.core.algorithms import ALGORITHMS

    name = baseline_name(scenario.algorithm.name, scenario.algorithm.order)
    return None if name is None else replace(scenario, algorithm=ALGORITHMS[name])


def baseline_run(scenario: Scenario, *, dt: float, method: str, duration: float) -> dict[str, np.ndarray] | None:
    """The no-observer baseline on the ideal graph (:func:`baseline_scenario`), same gains, tick and method."""
    base = baseline_scenario(scenario)
    if base is None:
        return None
    with np.errstate(all="ignore"):  # an unstable baseline gives non-finite values; health then skips it
        ts, _ = ideal_run(base, dt=dt, method=method, duration=duration, label=f"baseline {base.algorithm.name}")
    return ts


def ideal_run(scenario: Scenario, *, dt: float | None = None, method: str | None = None,
              duration: float | None = None, record_dt: float | None = None, label: str = "ideal",
              discretization: str | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Run the reference simulator with the scenario's settings unless overridden.

    An Euler run (the ideal run "of the same tick" of every distributed run) takes the sgn terms as the agents
    do, ``[runtime] discretization``, unless ``discretization`` says otherwise; RK4 is always explicit.
    """
    sim = scenario.simulation
    sim = replace(sim, dt=dt or sim.dt, method=method or sim.method, record_dt=record_dt or sim.record_dt)
    T = duration or scenario.duration
    if discretization is None:
        discretization = scenario.runtime.discretization if sim.method == "euler" else "explicit"
    with Progress(T, label) as bar:
        ts = simulate(scenario.problem(), duration=T, dt=sim.dt, method=sim.method, record_dt=sim.record_dt,
                      progress=bar.update, discretization=discretization)
    return ts, run_meta(scenario, dt=sim.dt, method=sim.method, duration=T, kind="ideal")


def simulate_to_dir(scenario: Scenario, out: Path, *, force: bool = False, **overrides: Any) -> dict[str, Any]:
    """Ideal run → ``out``: timeseries, metrics, figures, report. Returns the metrics.

    ``out`` may hold an earlier ``simulate`` run (replaced); a folder of another kind of run (``lftrack run``,
    ``--virtual``, a sweep) is refused with :class:`~lftrack.agents.rundir.RunDirInUse` unless ``force``."""
    with RunDir(out, "simulate", force=force) as run:
        run.write_json("scenario.json", scenario_record(scenario))
        with np.errstate(over="ignore", invalid="ignore"):  # a diverging run ends "diverged" (RunDir), quietly
            ts, meta = ideal_run(scenario, **overrides)
            baseline = baseline_run(scenario, dt=meta["dt"], method=meta["method"], duration=meta["duration"])
            return run.write_results(ts, meta, baseline=baseline)
