"""Deterministic virtual-time runs: the real agent cores, codec and checks, on a discrete-event scheduler.

Every agent is a :class:`~lftrack.agents.runtime._virtual_agent.VirtualAgent` on one :class:`VirtualScheduler`
(simulated seconds), connected through a :class:`~lftrack.transport.memory.MemoryBus` and a shared
:class:`~lftrack.transport.faults.FaultInjector`, so each message is encoded, faulted, delivered, decoded and
checked exactly as on the real path. Nothing reads a clock; all randomness comes from ``seed``:

- tick jitter of agent ``i`` (index in ``scenario.agent_ids``): ``SeedSequence([seed, 0, i])``;
- link faults: ``seed`` itself, or mixed with the scenario's ``network.seed`` when it has one.

Same scenario, faults and seed → bit-identical records and time series. A run leaves the same run
directory as ``lftrack run`` (:func:`lftrack.agents.runtime.results.write_distributed_run`, ``kind = "virtual"``),
plus ``faults.json`` (model, seeds, counters) and ``fault_events.jsonl`` (every injected fault).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from lftrack.agents.progress import Progress
from lftrack.agents.rundir import RunDir, scenario_record
from lftrack.agents.runtime._virtual_agent import VirtualAgent, VirtualScheduler
from lftrack.agents.runtime.agent import cores_for
from lftrack.agents.runtime.command import agent_scenario_file
from lftrack.agents.runtime.guard import guard_for
from lftrack.agents.runtime.results import analyse_run, write_distributed_run
from lftrack.agents.runtime.telemetry import TelemetryWriter
from lftrack.scenarios import Scenario, network_spec
from lftrack.transport.faults import FaultInjector, FaultModel, FaultStatistics, Partition, fault_seed
from lftrack.transport.memory import MemoryBus

__all__ = ["VirtualRun", "VirtualScheduler", "fault_model_of", "run_virtual", "run_virtual_to_dir",
           "simulate_virtual", "summarize"]


@dataclass(frozen=True)
class VirtualRun:
    """What a virtual run produced."""

    records: dict[str, list[dict[str, Any]]]  # per agent: tick / event / stats records
    fault_events: list[dict[str, Any]]  # every injected fault: {"t", "link" | "agent" | "window", "kind", ...}
    fault_statistics: FaultStatistics
    link_statistics: dict[str, dict[str, int]]
    model: FaultModel
    seed: int
    fault_seed: int
    duration: float


def fault_model_of(scenario: Scenario, faults: FaultModel | None = None) -> FaultModel:
    """``faults``, or the scenario's own (its ``[network]`` table, parsed at load; none if absent)."""
    return scenario.faults if faults is None else faults


def _partition_events(agents: dict[str, VirtualAgent], part: Partition, what: str,
                      events: list[dict[str, Any]]) -> None:
    events.append({"t": part.start if what == "partition_start" else part.end, "kind": what,
                   "window": [part.start, part.end]})
    for a, agent in agents.items():
        cut = sorted({b for b in agents if b != a and (part.cuts(a, b) or part.cuts(b, a))})
        if cut and agent.up:
            agent.event(what, peers=cut, start=part.start, end=part.end)


def simulate_virtual(scenario: Scenario, *, run_id: str = "virtual", seed: int = 0, duration: float | None = None,
                     faults: FaultModel | None = None, progress: bool = True,
                     record_inputs: bool = False) -> VirtualRun:
    """Run ``scenario`` in virtual time with ``faults`` (default: the scenario's ``[network]``).

    ``record_inputs``: the records also hold every input of each core (``rx``, ``restart``), for
    :mod:`~lftrack.agents.runtime.replay`; real runs always record them, virtual ones on request (memory)."""
    model = fault_model_of(scenario, faults)
    duration = float(duration or scenario.duration)
    sched = VirtualScheduler()
    bus = MemoryBus(sched)
    events: list[dict[str, Any]] = []
    link_seed = fault_seed(seed, model)
    injector = FaultInjector(model, seed=link_seed, clock=sched.now, events=events.append)
    rt = scenario.runtime
    guard = guard_for(scenario, duration, model)
    agents = {
        a: VirtualAgent(core, run=run_id, rate=rt.rate_of(a), jitter=rt.jitter, duration=duration,
                        offset=model.clock_offset(a), rng=np.random.default_rng(np.random.SeedSequence([seed, 0, i])),
                        sched=sched, bus=bus, model=model, injector=injector, report=events.append, guard=guard,
                        record_inputs=record_inputs)
        for i, (a, core) in enumerate(cores_for(scenario, run_id).items())}
    for agent in agents.values():
        agent.start()
    for crash in model.crashes:
        sched.call_at(crash.at, partial(agents[crash.agent].crash, crash))
    for part in model.partitions:
        sched.call_at(part.start, partial(_partition_events, agents, part, "partition_start", events))
        sched.call_at(part.end, partial(_partition_events, agents, part, "partition_end", events))
    with np.errstate(all="ignore"), Progress(duration, f"virtual {scenario.name}", enabled=None if progress
                                                 else False) as bar:
        t = 0.0
        while sched.pending:
            t += 1.0
            sched.run_until(t)
            bar.update(min(t, duration))
    for agent in agents.values():
        agent.records.append(agent.stats())
    return VirtualRun({a: agent.records for a, agent in agents.items()}, events, injector.statistics(),
                      {k: dict(v) for k, v in injector.link_statistics().items()}, model, seed, link_seed, duration)


def run_virtual(scenario: Scenario, *, run_id: str = "virtual", seed: int = 0, duration: float | None = None,
                faults: FaultModel | None = None) -> dict[str, list[dict[str, Any]]]:
    """Per-agent records of a virtual run (the telemetry format of real runs)."""
    return simulate_virtual(scenario, run_id=run_id, seed=seed, duration=duration, faults=faults).records


def run_virtual_to_dir(scenario: Scenario, out: Path, **kw: Any) -> dict[str, Any]:
    """A virtual run → the run directory at ``out`` (same files as ``lftrack run``). Returns the metrics.

    Keywords are those of :func:`simulate_virtual`. The metrics gain ``virtual`` (seeds, wall time,
    speed-up) and ``faults`` (what was injected).
    """
    out = Path(out)
    with RunDir(out, "virtual", fresh=True) as rundir:
        rundir.write_json("scenario.json", scenario_record(scenario))
        agent_scenario_file(scenario, out / "agents")  # what `lftrack replay` rebuilds the cores from
        started = time.perf_counter()  # reporting only: the run itself never reads a clock
        result = simulate_virtual(scenario, **kw)
        wall = time.perf_counter() - started
        for agent, records in result.records.items():
            with TelemetryWriter(out / "agents" / f"{agent}.telemetry") as writer:
                for record in records:
                    writer.write(record)
        faults = {"model": network_spec(result.model), "seed": result.seed, "fault_seed": result.fault_seed,
                  "statistics": result.fault_statistics._asdict(), "links": result.link_statistics}
        rundir.write_json("faults.json", faults)
        with open(out / "fault_events.jsonl", "w", encoding="utf-8") as f:
            f.writelines(json.dumps(e, sort_keys=True) + "\n" for e in result.fault_events)
        extra = {"virtual": {"seed": result.seed, "fault_seed": result.fault_seed, "wall_s": wall,
                             "speedup": result.duration / wall if wall > 0 else None},
                 "faults": {"statistics": faults["statistics"], "links": result.link_statistics}}
        return write_distributed_run(rundir, scenario, result.records, kind="virtual", duration=result.duration,
                                     extra=extra, faults=result.model)


def summarize(scenario: Scenario, records: dict[str, list[dict[str, Any]]], *, duration: float,
              ideal: dict[str, np.ndarray] | None = None,
              faults: FaultModel | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The time series and the metrics a run directory would hold, without writing files (tests, sweeps).

    The analysis of :func:`write_distributed_run` (:func:`~lftrack.agents.runtime.results.analyse_run`,
    ``kind = "virtual"``); ``metrics["ideal"]`` holds the ideal run's own ``tracking_tail_max`` and
    ``d_growth_last_tail``. Pass ``ideal`` (the ideal time series) to reuse one across runs, ``faults`` (the model
    the run applied, default the scenario's) for what the health and fault sections describe.
    """
    analysis = analyse_run(scenario, records, duration=duration, kind="virtual", ideal=ideal, faults=faults)
    return analysis.ts, analysis.metrics
