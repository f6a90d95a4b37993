"""Test helpers for lftrack users: run a scenario (in virtual time, with faults) and ask what happened.

The pytest plugin (:mod:`lftrack.agents.testing.plugin`, registered as ``lftrack`` through the ``pytest11`` entry
point) gives the fixture ``lftrack_run``, a wrapper around :func:`run`::

    def test_survives_loss(lftrack_run):
        result = lftrack_run("paper-first-order", faults={"default": {"loss": 0.2}}, duration=40)
        assert tail_error(result) < 1.0
        assert result.events("peer_lost") == []

``faults`` is ``None`` (the scenario's own ``[network]`` table), a ``[network]``-style dict, or a
:class:`~lftrack.transport.faults.FaultModel` (``FaultModel.none()`` for a clean network).
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lftrack.agents.analysis.metrics import error_signals, tail_per_follower
from lftrack.agents.analysis.timeseries_io import load_npz
from lftrack.agents.runtime.telemetry import read_records
from lftrack.agents.runtime.virtual import simulate_virtual, summarize
from lftrack.scenarios import Scenario, load, parse_network
from lftrack.transport.faults import FaultModel, FaultStatistics

__all__ = ["RunResult", "d_growth", "loss_rate", "ratio_to_ideal", "resolve_faults", "run", "tail_error",
           "tracking_error", "window_error"]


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


def resolve_faults(scenario: Scenario, faults: FaultModel | Mapping[str, Any] | None) -> FaultModel | None:
    """A :class:`FaultModel` from a model, a ``[network]``-style dict, or ``None`` (the scenario's own)."""
    if faults is None or isinstance(faults, FaultModel):
        return faults
    return parse_network(faults, agents=scenario.agent_ids, source=f"{scenario.name} (test faults)")


def run(scenario: str | Scenario, *, faults: FaultModel | Mapping[str, Any] | None = None, virtual: bool = True,
        duration: float | None = None, seed: int = 0, out: Path | None = None) -> RunResult:
    """Run ``scenario``; in virtual time unless ``virtual=False`` (real processes over Zenoh, needs ``out``).

    A virtual run is analysed in memory (the metrics of ``metrics.json``, no files) unless ``out`` is given,
    in which case the full run directory is written there as well.
    """
    sc = scenario if isinstance(scenario, Scenario) else load(scenario)
    model = resolve_faults(sc, faults)
    if not virtual:
        return _real(sc, model, duration, seed, out)
    if out is not None:
        from lftrack.agents.runtime.virtual import run_virtual_to_dir

        metrics = run_virtual_to_dir(sc, out, faults=model, duration=duration, seed=seed, progress=False)
        return _from_dir(sc, metrics, Path(out))
    result = simulate_virtual(sc, faults=model, duration=duration, seed=seed, progress=False)
    ts, metrics = summarize(sc, result.records, duration=result.duration)
    return RunResult(sc, metrics, ts, result.records, result.fault_statistics, result.fault_events)


def _from_dir(sc: Scenario, metrics: dict[str, Any], out: Path) -> RunResult:
    ts, _ = load_npz(out / "timeseries.npz")
    records = {p.stem: read_records(p) for p in sorted((out / "agents").glob("*.telemetry"))}
    return RunResult(sc, metrics, ts, records, path=out)


def _real(sc: Scenario, model: FaultModel | None, duration: float | None, seed: int, out: Path | None) -> RunResult:
    from lftrack.agents.runtime import launch

    run_to_dir = getattr(launch, "run_to_dir", None)
    if run_to_dir is None:
        raise NotImplementedError("real runs need lftrack.agents.runtime.launch.run_to_dir, which this lftrack lacks; "
                                  "use virtual=True")
    params = inspect.signature(run_to_dir).parameters
    kwargs: dict[str, Any] = {"duration": duration}
    if model is not None and not model.is_none:
        if "faults" not in params:
            raise NotImplementedError("injected faults in real runs are not supported by "
                                      "lftrack.agents.runtime.launch.run_to_dir yet; use virtual=True")
        kwargs["faults"] = model
    if "seed" in params:
        kwargs["seed"] = seed
    if out is None:
        raise ValueError("a real run writes its run directory: give out=")
    return _from_dir(sc, run_to_dir(sc, Path(out), **kwargs), Path(out))


def tracking_error(result: RunResult, followers: Sequence[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(t, |x_i - x0|)``: the grid ``(T,)`` and the error per follower ``(T, N)`` (NaN where no data).

    ``followers`` selects columns (ids like ``"f3"``), e.g. to leave out one that crashed for good.
    """
    ts = result.timeseries
    err = error_signals({k: ts[k] for k in ("t", "x", "x0")})["tracking"]  # the norm of metrics.json
    if followers is not None:
        ids = result.scenario.graph.ids
        err = err[:, [ids.index(f) for f in followers]]
    return ts["t"], err


def window_error(result: RunResult, start: float, end: float) -> np.ndarray:
    """Max tracking error per follower over ``[start, end)``, shape ``(N,)`` (NaN if a follower is NaN)."""
    t, err = tracking_error(result)
    return err[(t >= start) & (t < end)].max(axis=0)


def tail_error(result: RunResult, tail: float | None = None, followers: Sequence[str] | None = None) -> float:
    """Steady tracking error: max over followers of ``|x_i - x0|`` over the tail window.

    By default the window of the run's metrics (``metrics["tracking"]["tail_max_per_follower"]``); give
    ``tail`` (seconds) for another, computed the same way (:func:`~lftrack.agents.analysis.tail_per_follower`).
    ``inf`` if any value is not finite (a diverged follower, or one without data: crashed and not restarted,
    or the leader gone, so no ``x0``); pick ``followers`` to leave some out.
    """
    if tail is None:
        tracking = result.metrics["tracking"]
        per, coverage = tracking["tail_max_per_follower"], tracking["tail_coverage_per_follower"]
    else:
        t, err = tracking_error(result)
        maxima, covered = tail_per_follower(t, err, tail)
        ids = result.scenario.graph.ids
        per, coverage = dict(zip(ids, maxima, strict=True)), dict(zip(ids, covered, strict=True))
    names = list(per) if followers is None else list(followers)
    unknown = sorted(set(names) - set(per))
    if unknown:
        raise ValueError(f"no followers {unknown} in this run; its followers are {list(per)}")
    if any(coverage[f] != 1.0 or per[f] is None or not math.isfinite(per[f]) for f in names):
        return float("inf")
    return float(max(per[f] for f in names))


def ratio_to_ideal(result: RunResult) -> float:
    """:func:`tail_error` over the ideal graph's, run with Euler at the agents' tick (the metrics' tail window).

    Both come from the run's metrics (``metrics["ideal"]["tracking_tail_max"]``, written for every distributed
    run by :func:`~lftrack.agents.runtime.results.analyse_run`).
    """
    ideal = result.metrics.get("ideal", {})
    if "tracking_tail_max" not in ideal:
        raise ValueError("these metrics carry no ideal tracking tail (metrics['ideal']['tracking_tail_max']); "
                         "analyse the run with lftrack.agents.runtime.results.analyse_run")
    tail = ideal["tracking_tail_max"]
    return tail_error(result) / (math.nan if tail is None else tail)


def d_growth(result: RunResult) -> float:
    """Growth of ``max_i d_i`` over the metrics' tail window (``metrics["d"]["growth_last_tail"]``)."""
    return float(max(result.metrics["d"]["growth_last_tail"]))


def loss_rate(result: RunResult, src: str | None = None, dst: str | None = None) -> float:
    """Measured loss from the agents' counters: ``1 - received / sent`` over the matching links."""
    sent = received = 0
    for agent in result.records:
        for peer, n in result.stats(agent).get("sent", {}).items():
            if src in (None, agent) and dst in (None, peer):
                sent += n
                received += result.stats(peer).get("received", {}).get(agent, 0)
    if not sent:
        raise ValueError(f"no messages were sent on {src or '*'} -> {dst or '*'}")
    return 1.0 - received / sent
