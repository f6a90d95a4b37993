"""The public API, re-exported as ``lftrack.load_scenario``, ``lftrack.simulate``, ``lftrack.run_virtual``,
``lftrack.run`` and ``lftrack.RunResult``.

Every function takes a :class:`~lftrack.scenarios.Scenario` or the name/path of one and returns a
:class:`RunResult`. With ``out`` a run directory is written (the same files as the command line); without it,
``simulate`` and ``run_virtual`` analyse in memory. ``run`` starts real agent processes over Zenoh and always
writes its run directory.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lftrack.agents.analysis.timeseries_io import load_npz
from lftrack.agents.runtime.telemetry import read_records
from lftrack.agents.runtime.virtual import simulate_virtual, summarize
from lftrack.scenarios import Scenario, parse_network
from lftrack.scenarios import load as _load
from lftrack.transport.faults import FaultModel, FaultStatistics

__all__ = ["RunResult", "load_scenario", "resolve_faults", "run", "run_scenario", "run_virtual", "simulate"]

Faults = FaultModel | Mapping[str, Any] | None


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A shipped scenario by name (``"paper-first-order"``) or a TOML/JSON scenario file, validated."""
    return _load(name_or_path)


def _scenario(scenario: Scenario | str | Path) -> Scenario:
    return scenario if isinstance(scenario, Scenario) else _load(scenario)


@dataclass(frozen=True)
class RunResult:
    """One run: its metrics (as in ``metrics.json``), merged time series, per-agent records and faults."""

    scenario: Scenario
    metrics: dict[str, Any]
    timeseries: dict[str, np.ndarray]
    records: dict[str, list[dict[str, Any]]]
    faults: FaultStatistics | None = None  # what the fault injector did (virtual runs)
    fault_events: list[dict[str, Any]] = field(default_factory=list)
    path: Path | None = None  # the run directory, when one was written

    def events(self, what: str | None = None, agent: str | None = None) -> list[dict[str, Any]]:
        """Event records (``{"k": "event", "t", "what", ...}``), optionally of one kind and/or one agent."""
        return [r for a, recs in self.records.items() if agent in (None, a) for r in recs
                if r.get("k") == "event" and what in (None, r.get("what"))]

    def stats(self, agent: str) -> dict[str, Any]:
        """The last ``stats`` record of ``agent`` (sent, received, rejected, stale, overwritten, ...)."""
        return next((r for r in reversed(self.records[agent]) if r.get("k") == "stats"), {})


def resolve_faults(scenario: Scenario, faults: Faults) -> FaultModel | None:
    """A :class:`FaultModel` from a model, a ``[network]``-style dict, or ``None`` (the scenario's own)."""
    if faults is None or isinstance(faults, FaultModel):
        return faults
    return parse_network(faults, agents=scenario.agent_ids, source=f"{scenario.name} (test faults)")


def run_scenario(scenario: str | Path | Scenario, *, faults: Faults = None, virtual: bool = True,
                 duration: float | None = None, seed: int = 0, out: Path | None = None) -> RunResult:
    """Run ``scenario``; in virtual time unless ``virtual=False`` (real processes over Zenoh, needs ``out``).

    A virtual run is analysed in memory (the metrics of ``metrics.json``, no files) unless ``out`` is given,
    in which case the full run directory is written there as well.
    """
    sc = _scenario(scenario)
    model = resolve_faults(sc, faults)
    if not virtual:
        return _real(sc, model, duration, seed, out)
    if out is not None:
        from lftrack.agents.runtime.virtual import run_virtual_to_dir

        metrics = run_virtual_to_dir(sc, out, faults=model, duration=duration, seed=seed, progress=False)
        return _from_dir(sc, metrics, Path(out))
    result = simulate_virtual(sc, faults=model, duration=duration, seed=seed, progress=False)
    ts, metrics = summarize(sc, result.records, duration=result.duration, faults=result.model)
    return RunResult(sc, metrics, ts, result.records, result.fault_statistics, result.fault_events)


def _from_dir(sc: Scenario, metrics: dict[str, Any], out: Path) -> RunResult:
    ts, _ = load_npz(out / "timeseries.npz")
    records = {p.stem: read_records(p) for p in sorted((out / "agents").glob("*.telemetry"))}
    return RunResult(sc, metrics, ts, records, path=out)


def _real(sc: Scenario, model: FaultModel | None, duration: float | None, seed: int, out: Path | None) -> RunResult:
    from lftrack.agents.runtime.launch import run_to_dir

    if out is None:
        raise ValueError("a real run writes its run directory: give out=")
    if model is not None:  # the agents' own fault layer applies it (they load the scenario as it is)
        sc = dataclasses.replace(sc, faults=model)
    return _from_dir(sc, run_to_dir(sc, Path(out), duration=duration, seed=seed), Path(out))


def simulate(scenario: Scenario | str | Path, *, out: str | Path | None = None, dt: float | None = None,
             method: str | None = None, duration: float | None = None) -> RunResult:
    """The ideal-graph reference run (instant, lossless exchange), with the scenario's integrator unless given."""
    from lftrack.agents.analysis.health import assess
    from lftrack.agents.analysis.metrics import compute_metrics
    from lftrack.agents.simulate import baseline_run, ideal_run, simulate_to_dir

    sc = _scenario(scenario)
    if out is not None:
        metrics = simulate_to_dir(sc, Path(out), dt=dt, method=method, duration=duration)
        ts, _ = load_npz(Path(out) / "timeseries.npz")
        return RunResult(sc, metrics, ts, {}, path=Path(out))
    ts, meta = ideal_run(sc, dt=dt, method=method, duration=duration)
    metrics = compute_metrics(ts, meta)
    baseline = baseline_run(sc, dt=meta["dt"], method=meta["method"], duration=meta["duration"])
    metrics["health"] = assess(ts, metrics, meta, baseline=baseline)  # as in metrics.json
    return RunResult(sc, metrics, ts, {})


def run_virtual(scenario: Scenario | str | Path, *, seed: int = 0, duration: float | None = None,
                faults: Faults = None, out: str | Path | None = None) -> RunResult:
    """The agents in deterministic virtual time, with ``faults`` (default: the scenario's ``[network]``)."""
    return run_scenario(scenario, faults=faults, virtual=True, duration=duration, seed=seed,
                out=None if out is None else Path(out))


def run(scenario: Scenario | str | Path, *, out: str | Path, duration: float | None = None, seed: int = 0,
        faults: Faults = None) -> RunResult:
    """One OS process per agent over Zenoh on this machine; the run directory goes to ``out``."""
    return run_scenario(scenario, faults=faults, virtual=False, duration=duration, seed=seed, out=Path(out))
