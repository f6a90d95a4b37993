"""Replay: re-execute a recorded run's agents in virtual time from their own records, and compare.

A real agent records every input of its core (:class:`~lftrack.agents.runtime.shell.AgentShell` with
``record_inputs``): each message handed to the core (``rx``: arrival time, payload as received), each tick
(its time), each restart, and each new process life (a ``start`` event). A core is a pure state machine, so
feeding the same inputs in the same order to a fresh core must give the same tick records — to the bit, as
nothing in a core reads a clock or a random source. :func:`replay_run` does that for every agent of a run
directory and reports the largest difference from what the run recorded: the check of a distributed run that
holds at any CPU load (timing changes *what* happened, never whether the record explains it).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lftrack.agents.runtime.agent import AgentCore, DivergedError, cores_for
from lftrack.agents.runtime.telemetry import read_records
from lftrack.scenarios import Scenario, ScenarioError, load, parse
from lftrack.transport.errors import WireError
from lftrack.transport.wire import decode

__all__ = ["AgentReplay", "ReplayError", "RunReplay", "format_replay", "replay_agent", "replay_run", "run_scenario_of"]

TOLERANCE = 1e-9  # what "the run equals its replay" allows (a core is deterministic: it is 0.0 in practice)


class ReplayError(ValueError):
    """A run directory or record that cannot be replayed (what is missing, and why)."""


@dataclass(frozen=True)
class AgentReplay:
    """One agent replayed from its records."""

    agent: str
    ticks: int  # tick records the run has
    replayed: int  # ticks the replay did (equal to ``ticks`` unless the replay diverged or a record is missing)
    messages: int  # rx records fed to the core
    refused: int  # rx records the core refused again (a WireError, as it did in the run)
    lives: int  # process lives (a restarted process starts a fresh core)
    max_diff: float  # largest |replayed - recorded| over every tick value and message age (NaN == NaN)
    first_diff_t: float | None  # time of the first tick that differs by more than the tolerance
    first_diff_signal: str | None
    inputs_recorded: bool  # False: an agent with senders but no rx record (an old run, a virtual one without --record)

    @property
    def exact(self) -> bool:
        return self.inputs_recorded and self.replayed == self.ticks and self.max_diff <= TOLERANCE


@dataclass(frozen=True)
class RunReplay:
    agents: dict[str, AgentReplay]

    @property
    def max_diff(self) -> float:
        return max((a.max_diff for a in self.agents.values()), default=0.0)

    @property
    def exact(self) -> bool:
        return bool(self.agents) and all(a.exact for a in self.agents.values())

    def to_json(self) -> dict[str, Any]:
        return {"exact": self.exact, "max_diff": self.max_diff, "tolerance": TOLERANCE,
                "agents": {a: {**asdict(r), "exact": r.exact} for a, r in self.agents.items()}}


def _diff(replayed: Mapping[str, Any], recorded: Mapping[str, Any]) -> tuple[float, str | None]:
    """Largest |a - b| over the signals of two tick records (a signal only one side has is infinitely off)."""
    worst, name = 0.0, None
    for key in set(replayed) | set(recorded):
        if key not in replayed or key not in recorded:
            return math.inf, key
        a = np.asarray(replayed[key], dtype=float)
        b = np.asarray(recorded[key], dtype=float)
        if a.shape != b.shape:
            return math.inf, key
        both_nan = np.isnan(a) & np.isnan(b)
        d = np.where(both_nan, 0.0, np.abs(a - b))
        d = np.where(np.isnan(d), math.inf, d)  # NaN on one side only
        if d.size and float(d.max()) > worst:
            worst, name = float(d.max()), key
    return worst, name


def replay_agent(scenario: Scenario, run: str, agent: str, records: Iterable[Mapping[str, Any]]) -> AgentReplay:
    """Feed ``agent``'s recorded inputs to fresh cores of ``scenario`` (one per process life) and compare."""
    core: AgentCore | None = None
    ticks = replayed = messages = refused = lives = 0
    worst, first_t, first_signal = 0.0, None, None
    inputs = False  # any rx seen; an agent nobody sends to (the leader) has nothing to record
    listens = False
    for r in records:
        kind = r.get("k")
        if kind == "event" and r.get("what") == "start":
            life_run = r.get("data_run") or r.get("run") or run  # the run id its estimates carried
            core = cores_for(scenario, life_run)[agent]  # a (re)started process: a fresh core
            lives += 1
            listens = listens or bool(core.senders)
        elif core is None:
            continue
        elif kind == "rx":
            inputs = True
            messages += 1
            try:
                core.on_message(decode(r["p"]), r["t"])
            except WireError:
                refused += 1
        elif kind == "restart":
            core.restart(r["t"], resume=bool(r["resume"]), down_for=float(r["down_for"]))
        elif kind == "tick":
            ticks += 1
            try:
                core.tick(r["t"])
            except DivergedError:
                continue  # the run's core did not diverge here (it wrote a tick): counted as a missing tick
            replayed += 1
            d_values, signal = _diff(core.telemetry(), r["v"])
            d_ages, _ = _diff(core.ages(r["t"]), r.get("age", {}))
            d = max(d_values, d_ages)
            if d > worst:
                worst = d
            if d > TOLERANCE and first_t is None:
                first_t, first_signal = float(r["t"]), signal or "age"
    return AgentReplay(agent, ticks, replayed, messages, refused, lives, worst, first_t, first_signal,
                       inputs or not listens)


def run_scenario_of(run_dir: Path) -> Scenario:
    """The scenario a run directory's agents ran: ``agents/scenario.json`` (what local agents load), else the
    file recorded in ``scenario.json``."""
    run_dir = Path(run_dir)
    spec = run_dir / "agents" / "scenario.json"
    if spec.is_file():
        return load(spec)
    record = run_dir / "scenario.json"
    try:
        table = json.loads(record.read_text(encoding="utf-8"))["file"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ReplayError(f"{run_dir}: no scenario to replay with (neither {spec} nor a readable {record}: {exc})"
                          ) from exc
    try:
        return parse(table, source=str(record))
    except ScenarioError as exc:
        raise ReplayError(f"{record}: the recorded scenario does not load: {exc}") from exc


def _run_id(records: Iterable[Mapping[str, Any]]) -> str | None:
    """The run id of the first start event (``data_run``: what the estimates of that start carried)."""
    for r in records:
        if r.get("k") == "event" and r.get("what") == "start":
            run = r.get("data_run") or r.get("run")
            if isinstance(run, str):
                return run
    return None


def replay_run(run_dir: Path, *, agents: Iterable[str] | None = None) -> RunReplay:
    """Replay every agent (or ``agents``) of the run directory ``run_dir``.

    A run still going (or abandoned, or killed) replays as far as its agents flushed their records."""
    run_dir = Path(run_dir)
    folder = run_dir / "agents"
    if not folder.is_dir():
        raise ReplayError(f"{run_dir} is not a distributed run directory: it has no agents/ folder "
                          "(ideal `simulate` runs have no agents to replay)")
    scenario = run_scenario_of(run_dir)
    wanted = list(agents) if agents is not None else [a for a in scenario.agent_ids
                                                        if (folder / f"{a}.telemetry").exists()]
    out: dict[str, AgentReplay] = {}
    for agent in wanted:
        if agent not in scenario.agent_ids:
            raise ReplayError(f"{agent!r} is not an agent of {scenario.name}: {scenario.agent_ids}")
        path = folder / f"{agent}.telemetry"
        if not path.exists():
            raise ReplayError(f"{path}: no telemetry for {agent}")
        records = read_records(path)
        run = _run_id(records)
        if run is None:
            raise ReplayError(f"{path}: no start event naming the run id (recorded by lftrack >= 0.2.1)")
        out[agent] = replay_agent(scenario, run, agent, records)
    return RunReplay(out)


def format_replay(result: RunReplay) -> str:
    """A table, one line per agent, then the verdict."""
    lines = [f"{'agent':<10} {'ticks':>7} {'replayed':>8} {'messages':>9} {'lives':>5} {'max diff':>10}  first diff"]
    for a, r in result.agents.items():
        first = "-" if r.first_diff_t is None else f"t = {r.first_diff_t:.4f} s ({r.first_diff_signal})"
        if not r.inputs_recorded:
            first = "no inputs recorded: not replayable"
        lines.append(f"{a:<10} {r.ticks:>7} {r.replayed:>8} {r.messages:>9} {r.lives:>5} {r.max_diff:>10.3g}  {first}")
    verdict = "equals its replay" if result.exact else "DIFFERS from its replay"
    lines.append(f"the run {verdict}: largest difference {result.max_diff:.3g} (tolerance {TOLERANCE:g})")
    return "\n".join(lines)
