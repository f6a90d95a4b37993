"""Turn per-agent telemetry into a run directory: merged time series, ideal overlay, network statistics.

Used by every distributed run (real processes, containers, virtual time), so they all leave the same files.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from lftrack.agents.rundir import RunDir
from lftrack.agents.runtime.telemetry import merge
from lftrack.agents.simulate import ideal_run, run_meta
from lftrack.scenarios import Scenario

__all__ = ["ideal_tick", "merge_run", "network_statistics", "write_distributed_run"]


def ideal_tick(scenario: Scenario) -> float:
    """The ideal run "of the same tick": Euler with ``dt`` = the followers' slowest tick period."""
    return 1.0 / min(scenario.runtime.rate_of(f) for f in scenario.graph.ids)


def merge_run(scenario: Scenario, records: Mapping[str, list[dict[str, Any]]],
              duration: float) -> dict[str, np.ndarray]:
    """The one merge of every distributed run: the scenario's record grid, ends held for two ticks."""
    grid = np.round(np.arange(0.0, duration + 1e-9, scenario.simulation.record_dt), 9)
    return merge(records, scenario.graph.ids, grid, hold=2.0 * ideal_tick(scenario))


def _quantiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p95": None, "max": None, "samples": 0}
    arr = np.asarray(values, dtype=float)
    return {"p50": float(np.percentile(arr, 50)), "p95": float(np.percentile(arr, 95)), "max": float(arr.max()),
            "samples": int(arr.size)}


def _summed_stats(records: list[dict[str, Any]]) -> dict[str, Any]:
    total: dict[str, Any] = {"sent": {}, "received": {}, "rejected": {}, "missed": 0, "stale": 0, "overwritten": 0,
                             "expired": 0}
    for rec in (r for r in records if r.get("k") == "stats"):
        for name in ("sent", "received", "rejected"):
            for key, n in rec.get(name, {}).items():
                total[name][key] = total[name].get(key, 0) + n
        for name in ("missed", "stale", "overwritten", "expired"):
            total[name] += rec.get(name, 0)
    return total


def network_statistics(records: Mapping[str, list[dict[str, Any]]], rates: Mapping[str, float],
                       speed: float) -> dict[str, Any]:
    """Messages per link, rejections by reason, message age at use, tick period achieved and missed ticks."""
    agents: dict[str, Any] = {}
    links: dict[str, dict[str, int]] = {}
    ages: list[float] = []
    for agent, recs in records.items():
        ticks = [r for r in recs if r.get("k") == "tick"]
        stats = _summed_stats(recs)  # one stats record per run of the agent (restarts append)
        t = np.array([r["t"] for r in ticks])
        period = np.diff(t) / speed if t.size > 1 else np.array([])
        nominal = 1.0 / rates[agent] / speed
        late = np.array([r.get("late", 0.0) for r in ticks])
        agent_ages = [a for r in ticks for a in r.get("age", {}).values()]
        ages += agent_ages
        agents[agent] = {
            "ticks": len(ticks),
            "rate_hz": rates[agent],
            "tick_period_wall_s": {"nominal": nominal, "mean": float(period.mean()) if period.size else None,
                                   "p95": float(np.percentile(period, 95)) if period.size else None},
            "late_p95_s": float(np.percentile(late, 95)) if late.size else None,
            "missed_ticks": int(stats.get("missed", 0)),
            # a tick is on time if it started within half a period of its slot; skipped slots count as late
            "on_time_fraction": (float(np.sum(late <= 0.5 * nominal) / (late.size + int(stats.get("missed", 0))))
                                 if late.size else None),
            "received": stats.get("received", {}),
            "rejected": stats.get("rejected", {}),
            "stale": stats.get("stale", 0),
            "overwritten": stats.get("overwritten", 0),
            "expired": stats.get("expired", 0),  # values dropped for age (runtime.max_age)
            "message_age_s": _quantiles(agent_ages),
            "events": [r for r in recs if r.get("k") == "event"],
        }
        for dst, n in stats.get("sent", {}).items():
            links.setdefault(f"{agent}->{dst}", {"sent": 0, "received": 0})["sent"] = n
        for src, n in stats.get("received", {}).items():
            links.setdefault(f"{src}->{agent}", {"sent": 0, "received": 0})["received"] = n
    for link in links.values():
        link["lost"] = max(link["sent"] - link["received"], 0)
    return {"agents": agents, "links": dict(sorted(links.items())), "message_age_s": _quantiles(ages)}


def write_distributed_run(run: RunDir, scenario: Scenario, records: Mapping[str, list[dict[str, Any]]], *,
                          kind: str, duration: float, speed: float | None = None,
                          extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Merge telemetry, run the ideal reference of the same tick, write everything. Returns the metrics."""
    dt = ideal_tick(scenario)
    ts = merge_run(scenario, records, duration)
    ideal, _ = ideal_run(scenario, dt=dt, method="euler", duration=duration, label="ideal (same tick)")
    meta = run_meta(scenario, dt=dt, method=f"agents @ {1 / dt:g} Hz", duration=duration, kind=kind)
    rates = {a: scenario.runtime.rate_of(a) for a in records}
    net = network_statistics(records, rates, speed or scenario.runtime.speed)
    extra_metrics = {"network": net, "ideal": {"dt": dt, "method": "euler"}, **(extra or {})}
    lines = [f"- {name}: {a['ticks']} ticks, missed {a['missed_ticks']}, on time "
             f"{(a['on_time_fraction'] or 0) * 100:.1f}%, message age p50/p95 "
             f"{_fmt(a['message_age_s']['p50'])}/{_fmt(a['message_age_s']['p95'])} s, rejected {a['rejected']}"
             for name, a in net["agents"].items()]
    sections = {"Network": "\n".join(lines),
                "Ideal overlay": f"Dashed grey: the ideal graph with Euler at dt = {dt:g} s (the agents' tick)."}
    return run.write_results(ts, meta, ideal=ideal, extra_metrics=extra_metrics, extra_sections=sections)


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.4f}"
