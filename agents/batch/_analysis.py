"""A batched run → what the agent runner's records would give: the merged time series, the network section, and
the one analysis (:func:`~lftrack.agents.runtime.results.analyse_run`, with ``ts`` and ``network`` given).

The time series is the agents' merge (:func:`~lftrack.agents.runtime.telemetry.merge`: the same resampling, the
same two-tick hold) of the ticks the engine recorded; :func:`network_of` builds the dict of
:func:`~lftrack.agents.runtime.results.network_statistics` from the engine's counters instead of one record per
tick (tests/batch check that both agree on a fault-free run).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lftrack.agents.batch.engine import BatchRuns
from lftrack.agents.runtime.results import RunAnalysis, analyse_run, ideal_tick
from lftrack.agents.runtime.telemetry import resampler
from lftrack.scenarios import Scenario
from lftrack.transport.faults import FaultModel

__all__ = ["analyse_batched", "network_of", "records_of", "series_of"]


def _quantiles(values: np.ndarray) -> dict[str, float | None]:
    """:func:`lftrack.agents.runtime.results._quantiles` on an array (no list of Python floats in between)."""
    if values.size == 0:
        return {"p50": None, "p95": None, "max": None, "samples": 0}
    p50, p95 = np.percentile(values, [50, 95])
    return {"p50": float(p50), "p95": float(p95), "max": float(values.max()), "samples": int(values.size)}


def series_of(scenario: Scenario, runs: BatchRuns, b: int, grid: np.ndarray) -> dict[str, np.ndarray]:
    """Run ``b``'s merged time series on ``grid`` (what ``merge_run`` makes of its records)."""
    hold = 2.0 * ideal_tick(scenario)
    t = runs.t[runs.rec]
    ts: dict[str, np.ndarray] = {"t": grid}
    for name, y in runs.leader.items():
        ts[name] = resampler(t, grid, hold)(y)
    upto = {i: runs.rec < runs.died[b, i] for i in range(scenario.graph.n)}  # the ticks follower i recorded
    by_death = {int(runs.died[b, i]): resampler(t[upto[i]], grid, hold) for i in upto}  # once per set of ticks
    for name in sorted(runs.followers):
        y = runs.followers[name]
        ts[name] = np.stack([by_death[int(runs.died[b, i])](y[upto[i], b, i]) for i in upto], axis=1)
    return ts


def _events(scenario: Scenario, runs: BatchRuns, b: int) -> dict[str, list[dict[str, Any]]]:
    duration = float(runs.duration)
    out: dict[str, list[dict[str, Any]]] = {
        a: [{"k": "event", "t": 0.0, "what": "start", "agent": a, "duration": duration, "speed": None,
             "virtual": True, "offset": 0.0}] for a in scenario.agent_ids}
    for i, fid in enumerate(scenario.graph.ids):
        k = int(runs.died[b, i])
        if k < runs.t.size:
            out[fid].append({"k": "event", "t": float(runs.t[k]), "what": "diverged", "agent": fid,
                             "detail": f"{fid}: non-finite estimates at t = {runs.t[k]:g}: the run diverged"})
    return out


def records_of(scenario: Scenario, runs: BatchRuns, b: int) -> dict[str, list[dict[str, Any]]]:
    """The records of run ``b`` without its tick records: events (divergence) only."""
    return _events(scenario, runs, b)


def _ticks(runs: BatchRuns, b: int, i: int | None) -> int:
    return int(runs.t.size if i is None else min(runs.died[b, i], runs.t.size))


def _period(runs: BatchRuns, n: int, speed: float) -> tuple[float | None, float | None]:
    """Mean and p95 of the wall time between the first ``n`` ticks: the same for every run that ticked as long."""
    key = (n, speed)
    if key not in runs.periods:
        period = np.diff(runs.t[:n]) / speed
        runs.periods[key] = ((float(period.mean()), float(np.percentile(period, 95))) if period.size
                             else (None, None))
    return runs.periods[key]


def network_of(scenario: Scenario, runs: BatchRuns, b: int, speed: float | None = None) -> dict[str, Any]:
    """``metrics["network"]`` of run ``b`` (the dict :func:`network_statistics` makes from records)."""
    speed = speed or scenario.runtime.speed
    ids = scenario.graph.ids
    events = _events(scenario, runs, b)
    agents: dict[str, Any] = {}
    links: dict[str, dict[str, int]] = {}
    all_ages: list[np.ndarray] = []
    for idx, agent in enumerate(scenario.agent_ids):
        i = None if agent == "leader" else idx - 1
        n = _ticks(runs, b, i)
        t = runs.t[:n]
        mean, p95 = _period(runs, n, speed)
        rate = scenario.runtime.rate_of(agent)
        received: dict[str, int] = {}
        stale = overwritten = expired = 0
        ages: list[np.ndarray] = []
        if i is not None:
            for kind, box in runs.boxes.items():
                ls = runs.links[kind]
                for s, (src, _) in enumerate(ls.names[i]):
                    if not src:
                        continue
                    if box.received[b, i, s]:
                        received[src] = int(box.received[b, i, s])
                    stale += int(box.stale[b, i, s])
                    overwritten += int(box.overwritten[b, i, s])
                    expired += int(box.expired[b, i, s])
                    held = runs.ages[kind][:n, b, i, s]
                    ok = held >= 0
                    ages.append(t[ok] - runs.t[held[ok]])
        mine = np.concatenate(ages) if ages else np.array([])
        all_ages.append(mine)
        agents[agent] = {
            "ticks": n, "rate_hz": rate,
            "tick_period_wall_s": {"nominal": 1.0 / rate / speed, "mean": mean, "p95": p95},
            "late_p95_s": 0.0 if n else None, "missed_ticks": 0, "late_substeps": 0,
            "on_time_fraction": 1.0 if n else None, "received": received, "rejected": {}, "stale": stale,
            "overwritten": overwritten, "expired": expired, "message_age_s": _quantiles(mine),
            "control_rejected": {}, "overflowed": 0,  # no wire, no control plane, no receive queue
            "events": events[agent]}
    for kind, box in runs.boxes.items():
        ls = runs.links[kind]
        for i, row in enumerate(ls.names):
            for s, (src, dst) in enumerate(row):
                if not src:
                    continue
                j = None if src == "leader" else ids.index(src)
                sent = int(runs.sent[b, i, s]) if kind == "followers" else _ticks(runs, b, None)
                sent = min(sent, _ticks(runs, b, j)) if j is not None else sent
                rec = int(box.received[b, i, s])
                if sent or rec:
                    links[f"{src}->{dst}"] = {"sent": sent, "received": rec, "lost": max(sent - rec, 0), "rejected": {}}
    ages_all = np.concatenate(all_ages) if all_ages else np.array([])
    return {"agents": agents, "links": dict(sorted(links.items())), "message_age_s": _quantiles(ages_all)}


def analyse_batched(scenario: Scenario, runs: BatchRuns, b: int, model: FaultModel, *, duration: float,
                    grid: np.ndarray, ideal: dict[str, np.ndarray] | None = None,
                    baseline: dict[str, np.ndarray] | None = None,
                    ideal_stats: dict[str, Any] | None = None) -> RunAnalysis:
    """Run ``b`` analysed exactly as a virtual run is (``kind = "virtual"``)."""
    return analyse_run(scenario, records_of(scenario, runs, b), duration=duration, kind="virtual", ideal=ideal,
                       ts=series_of(scenario, runs, b, grid), faults=model, baseline=baseline,
                       network=network_of(scenario, runs, b), ideal_stats=ideal_stats)
