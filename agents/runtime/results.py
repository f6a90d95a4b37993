"""Turn per-agent telemetry into a run directory: merged time series, ideal overlay, network statistics.

Every distributed run (real processes, containers, network namespaces, virtual time) is analysed once, by
:func:`analyse_run`: the run directory (:func:`write_distributed_run`), the in-memory virtual runs
(:func:`lftrack.agents.runtime.virtual.summarize`), ``lftrack sweep``, ``lftrack collect --require-tracking``
and the pytest helpers all read its metrics, so they judge a run over the same tail window
(:data:`lftrack.agents.analysis.metrics.TAIL_WINDOW_S`) with the same (Euclidean) norms.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from lftrack.agents.analysis.faults import fault_meta
from lftrack.agents.analysis.health import assess
from lftrack.agents.analysis.metrics import compute_metrics, deviation_from_ideal
from lftrack.agents.rundir import RunDir
from lftrack.agents.runtime.telemetry import merge
from lftrack.agents.simulate import baseline_run, ideal_run, run_meta
from lftrack.scenarios import Scenario, network_spec
from lftrack.transport.faults import FaultModel

__all__ = ["RunAnalysis", "analyse_run", "baseline_reference", "ideal_reference", "ideal_summary", "ideal_tick",
           "merge_run", "network_statistics", "security_summary", "write_distributed_run"]

Records = Mapping[str, list[dict[str, Any]]]
"""Per agent id: its telemetry records (``tick``, ``event`` and ``stats``), as written by the agents."""


def ideal_tick(scenario: Scenario) -> float:
    """The ideal run "of the same tick": Euler with ``dt`` = the followers' slowest tick period."""
    return 1.0 / min(scenario.runtime.rate_of(f) for f in scenario.graph.ids)


def merge_run(scenario: Scenario, records: Records, duration: float) -> dict[str, np.ndarray]:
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
                             "expired": 0, "late_steps": 0, "rejected_from": {}, "control_rejected": {},
                             "overflowed": 0}
    for rec in records:
        if rec.get("k") == "event" and rec.get("what") == "control_rejected":
            for reason, n in rec.get("rejected", {}).items():
                total["control_rejected"][reason] = total["control_rejected"].get(reason, 0) + n
        elif rec.get("k") == "event" and rec.get("what") == "overflowed":
            total["overflowed"] += rec.get("dropped", 0)
        if rec.get("k") != "stats":
            continue
        for name in ("sent", "received", "rejected"):
            for key, n in rec.get(name, {}).items():
                total[name][key] = total[name].get(key, 0) + n
        for name in ("missed", "stale", "overwritten", "expired", "late_steps"):
            total[name] += rec.get(name, 0)
        for src, reasons in rec.get("rejected_from", {}).items():
            mine = total["rejected_from"].setdefault(src, {})
            for reason, n in reasons.items():
                mine[reason] = mine.get(reason, 0) + n
    return total


def network_statistics(records: Records, rates: Mapping[str, float], speed: float) -> dict[str, Any]:
    """Messages per link, rejections by reason, message age at use, tick period achieved and missed ticks.

    Per link ``src->dst``: ``sent``, ``received`` (kept), ``lost`` (sent but not kept: the network's) and, apart
    from those, ``rejected`` by reason: what arrived on the link's key and was refused (forged or broken traffic
    is never counted as sent, so it never hides as loss). Refusals on a key whose sender is not one of the
    receiver's are counted on ``other->dst``."""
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
            "late_substeps": int(stats.get("late_steps", 0)),  # sub-steps of its late ticks (stats counter late_steps)
            # a tick is on time if it started within half a period of its slot; skipped slots count as late
            "on_time_fraction": (float(np.sum(late <= 0.5 * nominal) / (late.size + int(stats.get("missed", 0))))
                                 if late.size else None),
            "received": stats.get("received", {}),
            "rejected": stats.get("rejected", {}),
            "stale": stats.get("stale", 0),
            "overwritten": stats.get("overwritten", 0),
            "expired": stats.get("expired", 0),  # values dropped for age (runtime.max_age)
            "control_rejected": stats["control_rejected"],  # start messages refused, by reason
            "overflowed": stats["overflowed"],  # received but dropped unread: the agent fell behind a flood
            "message_age_s": _quantiles(agent_ages),
            "events": [r for r in recs if r.get("k") == "event"],
        }
        for dst, n in stats.get("sent", {}).items():
            links.setdefault(f"{agent}->{dst}", {"sent": 0, "received": 0})["sent"] = n
        for src, n in stats.get("received", {}).items():
            links.setdefault(f"{src}->{agent}", {"sent": 0, "received": 0})["received"] = n
        for src, reasons in stats["rejected_from"].items():
            links.setdefault(f"{src}->{agent}", {"sent": 0, "received": 0})["rejected"] = dict(reasons)
    for link in links.values():
        link["lost"] = max(link["sent"] - link["received"], 0)
        link.setdefault("rejected", {})
    return {"agents": agents, "links": dict(sorted(links.items())), "message_age_s": _quantiles(ages)}


def security_summary(network: Mapping[str, Any]) -> dict[str, Any]:
    """``metrics["security"]``: what the agents refused, and whether the run was under attack.

    ``rejected``: estimate messages refused, by reason, over all agents; ``control_rejected``: start messages
    refused (``unauthorised`` and the decode reasons); ``overflowed``: samples dropped unread because an agent
    fell behind (a flood); ``by_link``: the links (``src->dst``, ``other->dst``) with refusals, by reason.
    ``under_attack``: something was refused. A run of lftrack's own agents refuses nothing (every genuine
    message is well formed, addressed, in bounds, on time), so any refusal means forged traffic, agents of
    different runs or versions on one network, or a run gone unstable (its estimates beyond the plausibility
    bound: seen on a machine so overloaded that ticks came seconds late): in any case not the run the numbers
    would suggest. ``overflowed`` alone is not evidence of an attack (an overloaded agent drops samples too).
    """
    rejected: dict[str, int] = {}
    control: dict[str, int] = {}
    overflowed = 0
    for a in network["agents"].values():
        for target, counts in ((rejected, a.get("rejected", {})), (control, a.get("control_rejected", {}))):
            for reason, n in counts.items():
                target[reason] = target.get(reason, 0) + n
        overflowed += a.get("overflowed", 0)
    by_link = {link: dict(c["rejected"]) for link, c in network["links"].items() if c.get("rejected")}
    total = sum(rejected.values()) + sum(control.values())
    return {"under_attack": bool(total), "rejected_total": total,
            "rejected": dict(sorted(rejected.items())), "control_rejected": dict(sorted(control.items())),
            "overflowed": overflowed, "by_link": by_link}


def ideal_reference(scenario: Scenario, duration: float) -> dict[str, np.ndarray]:
    """The ideal graph of the same tick over ``duration``: Euler at :func:`ideal_tick`, on the record grid."""
    ts, _ = ideal_run(scenario, dt=ideal_tick(scenario), method="euler", duration=duration,
                      label="ideal (same tick)")
    return ts


def baseline_reference(scenario: Scenario, duration: float) -> dict[str, np.ndarray] | None:
    """The no-observer baseline of the same order on the ideal graph of the same tick (Euler at :func:`ideal_tick`),
    or ``None`` when the scenario's algorithm is that baseline: what ``metrics["health"]`` compares with."""
    return baseline_run(scenario, dt=ideal_tick(scenario), method="euler", duration=duration)


def ideal_summary(scenario: Scenario, ideal: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """``metrics["ideal"]``: how the ideal run of the same tick itself does, over the same tail window.

    ``dt`` and ``method`` of the ideal run, its ``tracking_tail_max``, its ``d_growth_last_tail`` (per
    follower, ``None`` without an adaptive gain) and ``diverged`` (a non-finite position anywhere).
    """
    dt = ideal_tick(scenario)
    m = compute_metrics(ideal, {"followers": scenario.graph.ids, "dt": dt})
    return {"dt": dt, "method": "euler", "tracking_tail_max": m["tracking"]["tail_max"],
            "d_growth_last_tail": m.get("d", {}).get("growth_last_tail"),
            "diverged": not bool(np.all(np.isfinite(ideal["x"])))}


@dataclass(frozen=True)
class RunAnalysis:
    """One distributed run, analysed: what a run directory holds, before anything is written."""

    ts: dict[str, np.ndarray]  # the merged time series on the scenario's record grid
    ideal: dict[str, np.ndarray]  # the ideal graph of the same tick (ideal_reference)
    meta: dict[str, Any]  # the run description (run_meta), as saved with the time series
    metrics: dict[str, Any]  # compute_metrics + deviation_from_ideal, network and ideal (see analyse_run)

    @property
    def diverged(self) -> bool:
        """The run left the doubles: ``|x_i - x0|`` not finite (or no data) somewhere in the tail window, an
        agent's ``diverged`` event, or a message rejected as non-finite. What ``lftrack sweep`` marks."""
        tracking = self.metrics.get("tracking")
        if tracking is None or not math.isfinite(tracking["tail_max"]) or any(
                c != 1.0 for c in tracking["tail_coverage_per_follower"].values()):
            return True
        agents = self.metrics["network"]["agents"].values()
        return (any(e.get("what") == "diverged" for a in agents for e in a["events"])
                or any(a["rejected"].get("non_finite", 0) for a in agents))


def analyse_run(scenario: Scenario, records: Records, *, duration: float, kind: str, speed: float | None = None,
                ideal: Mapping[str, np.ndarray] | None = None,
                ts: Mapping[str, np.ndarray] | None = None, faults: FaultModel | None = None,
                baseline: Mapping[str, np.ndarray] | None = None,
                outages: Mapping[str, list[dict[str, Any]]] | None = None,
                network: Mapping[str, Any] | None = None,
                ideal_stats: Mapping[str, Any] | None = None) -> RunAnalysis:
    """The one analysis of a distributed run.

    Parameters
    ----------
    scenario : the scenario the agents ran.
    records : per agent id, its telemetry records.
    duration : simulated seconds of the run.
    kind : what ran it (``"run"``, ``"virtual"``, ``"collect"``, ``"netns"``), recorded in the meta.
    speed : simulated seconds per wall second (default: the scenario's), for the tick periods.
    ideal : the ideal run of the same tick (:func:`ideal_reference`); pass one to reuse it across runs.
    ts : an already merged time series (default: ``records`` merged by :func:`merge_run`).
    faults : the fault model the run applied (default: the scenario's own), for ``meta["faults"]``.
    baseline : the no-observer baseline (:func:`baseline_reference`); pass one to reuse it across runs.
    outages : per agent, liveliness outages ``{"lost", "back"}`` seen by a coordinator (shaded like crashes).
    network : the network section when the records hold no tick records (the batched engine counts instead).
    ideal_stats : :func:`ideal_summary` of ``ideal``; pass one with ``ideal`` to reuse it across runs.

    Returns
    -------
    A :class:`RunAnalysis`. Its ``metrics`` are :func:`~lftrack.agents.analysis.metrics.compute_metrics`
    (tail window :data:`~lftrack.agents.analysis.metrics.TAIL_WINDOW_S`, Euclidean norms, settling times,
    ``tracking.tail_max_per_follower``), plus ``deviation_from_ideal``, ``network``
    (:func:`network_statistics`), ``ideal`` (:func:`ideal_summary`) and ``health``
    (:func:`~lftrack.agents.analysis.health.assess`). ``meta["faults"]`` holds what was injected and when
    (:func:`~lftrack.agents.analysis.faults.fault_meta`).
    """
    dt = ideal_tick(scenario)
    merged = dict(ts) if ts is not None else merge_run(scenario, records, duration)
    reference = dict(ideal) if ideal is not None else ideal_reference(scenario, duration)
    meta = run_meta(scenario, dt=dt, method=f"agents @ {1 / dt:g} Hz", duration=duration, kind=kind)
    meta["faults"] = fault_meta(network_spec(scenario.faults if faults is None else faults), records, outages)
    metrics = compute_metrics(merged, meta)
    metrics["deviation_from_ideal"] = deviation_from_ideal(merged, reference)
    rates = {a: scenario.runtime.rate_of(a) for a in records}
    metrics["network"] = (dict(network) if network is not None
                          else network_statistics(records, rates, speed or scenario.runtime.speed))
    metrics["security"] = security_summary(metrics["network"])
    metrics["ideal"] = dict(ideal_stats) if ideal_stats is not None else ideal_summary(scenario, reference)
    base = baseline if baseline is not None else baseline_reference(scenario, duration)
    metrics["health"] = assess(merged, metrics, meta, baseline=base)
    return RunAnalysis(merged, reference, meta, metrics)


def write_distributed_run(run: RunDir, scenario: Scenario, records: Records, *, kind: str, duration: float,
                          speed: float | None = None, extra: Mapping[str, Any] | None = None,
                          faults: FaultModel | None = None) -> dict[str, Any]:
    """Analyse the run (:func:`analyse_run`, with the fault model it applied, default the scenario's) and write
    everything; ``extra`` joins the metrics (a coordinator's ``launcher.outages`` are shaded). Returns them."""
    outages = ((extra or {}).get("launcher") or {}).get("outages")
    with np.errstate(over="ignore", invalid="ignore"):  # |x_i - x0| may overflow: the run then ends "diverged"
        analysis = analyse_run(scenario, records, kind=kind, duration=duration, speed=speed, faults=faults,
                               outages=outages)
    net, dt = analysis.metrics["network"], analysis.metrics["ideal"]["dt"]
    lines = [f"- {name}: {a['ticks']} ticks, missed {a['missed_ticks']}, on time "
             f"{(a['on_time_fraction'] or 0) * 100:.1f}%, message age p50/p95 "
             f"{_fmt(a['message_age_s']['p50'])}/{_fmt(a['message_age_s']['p95'])} s, rejected {a['rejected']}"
             for name, a in net["agents"].items()]
    sections = {"Network": "\n".join(lines),
                "Ideal overlay": f"Dashed grey: the ideal graph with Euler at dt = {dt:g} s (the agents' tick)."}
    events = [{**r, "agent": r.get("agent", a)} for a, recs in records.items() for r in recs if r.get("k") == "event"]
    with np.errstate(over="ignore", invalid="ignore"):  # figures of an infinite error
        return run.write_results(analysis.ts, analysis.meta, ideal=analysis.ideal, metrics=analysis.metrics,
                                 extra_metrics=extra, extra_sections=sections, events=events)


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.4f}"
