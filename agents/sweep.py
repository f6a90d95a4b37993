"""``lftrack sweep``: where does a design break? The delay × loss grid in virtual time, over seeds and variants.

Every cell replaces the scenario's network by one constant delay (s) and one Bernoulli loss probability
on every link, and runs ``seeds`` virtual runs (seeds ``0 .. seeds-1``): on the batched engine
(:mod:`lftrack.agents.batch`) where it applies (``engine = "auto"``), else on the agent runner, in worker processes
(spawn). ``variants`` (:mod:`lftrack.agents.sweep_axes`: any scenario value, the algorithm, the tick rate) repeat
the grid, side by side. Each run is analysed by :func:`~lftrack.agents.runtime.results.analyse_run`, like every run
directory; its row holds:

- ``tail_error``: steady tracking error, max over followers and the tail window
  (:data:`~lftrack.agents.analysis.metrics.TAIL_WINDOW_S`) of ``|x_i - x0|`` (``metrics["tracking"]["tail_max"]``);
- ``d_growth``: growth of ``max_i d_i`` over the same window (the discrete-time drift of the adaptive gain);
- ``diverged``: a non-finite state, estimate or message (``RunAnalysis.diverged``; marked, not crashed);
- ``warnings``: the codes of the run's health warnings (``metrics["health"]``, ``;``-separated, empty when fine).

Cells average over seeds, with a 95 % t interval (:mod:`lftrack.agents.analysis.intervals`: ``tail_error_lo`` /
``tail_error_hi`` …); ``ratio_to_ideal`` divides by the same quantity of the ideal graph run with Euler at the
agents' tick (computed once per variant, shared by its runs). Writes ``sweep.csv`` (one row per run),
``sweep.json`` (grid, cells, runs, ideal) and the heat maps ``heatmap_tail_error.png``,
``heatmap_ratio_to_ideal.png``, ``heatmap_d_growth.png`` (diverged cells hatched, cells with warnings marked
with a red triangle), and ``report.md`` (:mod:`lftrack.agents.sweep_report`).
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lftrack.agents._sweep_runs import choose_engine, empty_row, fault_model, row_of, run_tasks
from lftrack.agents.analysis.health import baseline_name
from lftrack.agents.analysis.intervals import LEVEL, mean_interval
from lftrack.agents.analysis.metrics import TAIL_WINDOW_S, compute_metrics
from lftrack.agents.progress import Progress
from lftrack.agents.rundir import RunDir
from lftrack.agents.runtime.results import analyse_run, baseline_reference, ideal_reference, ideal_summary
from lftrack.agents.runtime.virtual import simulate_virtual
from lftrack.agents.sweep_axes import Variant
from lftrack.scenarios import Scenario

__all__ = ["HEATMAPS", "SweepTable", "run_cell", "sweep"]

HEATMAPS = {"tail_error": f"steady tracking error max|x_i - x0| (last {TAIL_WINDOW_S:g} s)",
            "ratio_to_ideal": "tail error / ideal graph (same tick)",
            "d_growth": f"growth of max d_i (last {TAIL_WINDOW_S:g} s)"}
_RUN_COLUMNS = ("variant", "delay", "loss", "seed", "tail_error", "d_growth", "diverged", "loss_measured", "warnings",
                "status", "engine")
_fault_model = fault_model


@dataclass(frozen=True)
class SweepTable:
    """The result of :func:`sweep`: per-run rows, per-cell means and intervals, the ideal references and the files.

    ``ideal`` and ``baseline`` are the first variant's; ``ideals`` and ``baselines`` hold every variant's by label.
    """

    delays: list[float]
    losses: list[float]
    runs: list[dict[str, Any]]
    cells: list[dict[str, Any]]
    ideal: dict[str, Any]
    out: Path
    baseline: dict[str, Any] = field(default_factory=dict)  # the no-observer baseline, ideal graph, same tick
    variants: list[str] = field(default_factory=lambda: [""])
    ideals: dict[str, dict[str, Any]] = field(default_factory=dict)
    baselines: dict[str, dict[str, Any]] = field(default_factory=dict)
    engines: dict[str, str] = field(default_factory=dict)  # per variant: "batch" or "agents (why)"

    def cell(self, delay: float, loss: float, variant: str | None = None) -> dict[str, Any]:
        label = self.variants[0] if variant is None else variant
        return next(c for c in self.cells if c["delay"] == delay and c["loss"] == loss and c["variant"] == label)

    def grid(self, metric: str, variant: str | None = None) -> np.ndarray:
        """``metric`` per cell of ``variant`` (default the first) as an array ``(len(delays), len(losses))`` (NaN
        where a cell diverged); ``metric_lo`` / ``metric_hi`` give its interval."""
        out = np.full((len(self.delays), len(self.losses)), np.nan)
        for i, d in enumerate(self.delays):
            for j, p in enumerate(self.losses):
                value = self.cell(d, p, variant).get(metric)
                out[i, j] = np.nan if value is None else value
        return out


def run_cell(scenario: Scenario, delay: float, loss: float, seed: int, duration: float,
             ideal: dict[str, np.ndarray] | None = None,
             baseline: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """One virtual run of the grid on the agent runner (in a worker process); never raises for a diverging run.

    ``ideal`` is the ideal run of the same tick (:func:`ideal_reference`), ``baseline`` the no-observer baseline
    (:func:`baseline_reference`); each is computed here when not given.
    """
    row = empty_row(delay, loss, seed)
    try:
        result = simulate_virtual(scenario, seed=seed, duration=duration, faults=fault_model(delay, loss),
                                  progress=False)
    except Exception as exc:  # a worker reports, the sweep goes on
        return {**row, "diverged": True, "status": f"error: {type(exc).__name__}: {exc}"}
    stats = result.fault_statistics
    with np.errstate(all="ignore"):  # |x_i - x0| may overflow: then the run is marked diverged
        if ideal is None:
            ideal = ideal_reference(scenario, duration)
        analysis = analyse_run(scenario, result.records, duration=duration, kind="virtual", ideal=ideal,
                               faults=result.model, baseline=baseline)
    return row_of(row, analysis, stats.offered, stats.lost)


def _mean(values: list[Any]) -> float | None:
    return mean_interval(values).mean


def _with_interval(cell: dict[str, Any], name: str, values: list[Any], scale: float | None = 1.0) -> None:
    iv = mean_interval(values)
    ok = scale is not None and iv.mean is not None

    def scaled(v: float | None) -> float | None:
        return None if v is None or not ok else v * scale  # type: ignore[operator]

    cell[name], cell[f"{name}_lo"], cell[f"{name}_hi"] = scaled(iv.mean), scaled(iv.lo), scaled(iv.hi)


def _cells(runs: list[dict[str, Any]], delays: list[float], losses: list[float], ideals: dict[str, dict[str, Any]],
           variants: list[str]) -> list[dict[str, Any]]:
    cells = []
    for v in variants:
        ideal = ideals[v]
        for d in delays:
            for p in losses:
                mine = [r for r in runs if r["delay"] == d and r["loss"] == p and r.get("variant", "") == v]
                cell: dict[str, Any] = {"variant": v, "delay": d, "loss": p, "seeds": len(mine)}
                tails = [r["tail_error"] for r in mine]
                _with_interval(cell, "tail_error", tails)
                _with_interval(cell, "ratio_to_ideal", tails, 1.0 / ideal["tail_error"] if ideal["tail_error"]
                               else None)
                _with_interval(cell, "d_growth", [r["d_growth"] for r in mine])
                cell.update(diverged=sum(bool(r["diverged"]) for r in mine),
                            warnings=sum(bool(r.get("warnings")) for r in mine),
                            warning_codes=sorted({c for r in mine for c in (r.get("warnings") or "").split(";") if c}),
                            loss_measured=_mean([r["loss_measured"] for r in mine]))
                cells.append(cell)
    return cells


def _ideal(scenario: Scenario, ts: dict[str, np.ndarray]) -> dict[str, Any]:
    """The sweep's ideal row, from :func:`ideal_summary` (what every run's ``metrics["ideal"]`` holds)."""
    with np.errstate(all="ignore"):  # the ideal graph may diverge too (an unstable gain): then it says so
        m = ideal_summary(scenario, ts)
    growth = m["d_growth_last_tail"]
    ok = not m["diverged"]
    return {"dt": m["dt"], "tail_error": m["tracking_tail_max"] if ok else None,
            "d_growth": max(growth) if growth is not None and ok else None, "diverged": m["diverged"]}


def _baseline(scenario: Scenario, ts: dict[str, np.ndarray] | None) -> dict[str, Any]:
    """The sweep's baseline row: the consensus baseline's tail error on the ideal graph of the same tick."""
    if ts is None:
        return {}
    with np.errstate(all="ignore"):
        tail = compute_metrics(ts, {"followers": scenario.graph.ids})["tracking"]["tail_max"]
    return {"algorithm": baseline_name(scenario.algorithm.name, scenario.algorithm.order),
            "tail_error": tail if math.isfinite(tail) else None}


def sweep(scenario: Scenario, delays: list[float], losses: list[float], *, seeds: int = 1, jobs: int = 1,
          out: Path, duration: float | None = None, engine: str = "auto",
          variants: list[Variant] | None = None) -> SweepTable:
    """Run the ``delays × losses`` grid (``seeds`` runs per cell, ``jobs`` processes) for ``scenario``, or for each
    of ``variants`` side by side; write the files to ``out``. ``engine``: ``"auto"`` (batched where it applies),
    ``"batch"`` or ``"agents"``."""
    for name, count in (("seeds", seeds), ("jobs", jobs)):
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {count!r}")
    if not delays or not losses:
        raise ValueError("give at least one delay and one loss probability")
    for d in delays:  # refuses a bad grid before any work is done: delays finite >= 0, losses in [0, 1]
        fault_model(d, 0.0)
    for p in losses:
        fault_model(0.0, p)
    if duration is not None and not (isinstance(duration, int | float) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a finite number > 0, got {duration!r}")
    delays, losses = [float(d) for d in delays], [float(p) for p in losses]
    variants = variants or [Variant("", scenario)]
    labels = [v.label for v in variants]
    if len(set(labels)) != len(labels):
        raise ValueError(f"two sweep variants share a label: {labels}")
    chosen = {v.label: choose_engine(v.scenario, engine) for v in variants}
    duration = float(duration or scenario.duration)
    with RunDir(Path(out), "sweep") as rundir:  # status.json: running, then complete, interrupted or failed
        return _sweep(scenario, delays, losses, seeds=seeds, jobs=jobs, out=rundir.path, duration=duration,
                      variants=variants, chosen=chosen)


def _sweep(scenario: Scenario, delays: list[float], losses: list[float], *, seeds: int, jobs: int, out: Path,
           duration: float, variants: list[Variant], chosen: dict[str, tuple[str, str]]) -> SweepTable:
    labels = [v.label for v in variants]
    tasks = [(d, p, s) for d in delays for p in losses for s in range(seeds)]
    runs: list[dict[str, Any]] = []
    ideals, baselines = {}, {}
    with Progress(len(tasks) * len(variants), f"sweep {scenario.name}") as bar:
        for v in variants:
            with np.errstate(all="ignore"):
                ideal_ts = ideal_reference(v.scenario, duration)
                baseline_ts = baseline_reference(v.scenario, duration)
            ideals[v.label], baselines[v.label] = _ideal(v.scenario, ideal_ts), _baseline(v.scenario, baseline_ts)
            done = len(runs)
            rows = run_tasks(v.scenario, tasks, engine=chosen[v.label][0], jobs=jobs, duration=duration,
                             ideal=ideal_ts, baseline=baseline_ts, progress=lambda n, done=done: bar.update(done + n))
            runs += [{**r, "variant": v.label} for r in rows]
    runs.sort(key=lambda r: (labels.index(r["variant"]), delays.index(r["delay"]), losses.index(r["loss"]), r["seed"]))
    engines = {label: e if e == "batch" else f"agents ({why})" for label, (e, why) in chosen.items()}
    table = SweepTable(delays, losses, runs, _cells(runs, delays, losses, ideals, labels), ideals[labels[0]], out,
                       baselines[labels[0]], labels, ideals, baselines, engines)
    _write(table, scenario, duration, seeds)
    return table


def _finite(value: Any) -> Any:
    """JSON-ready: non-finite floats become ``null`` (the runs that produced them are marked diverged)."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _write(table: SweepTable, scenario: Scenario, duration: float, seeds: int) -> None:
    from lftrack.agents._sweep_heatmap import draw_heatmaps
    from lftrack.agents.sweep_report import write_sweep_report

    with open(table.out / "sweep.csv", "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=_RUN_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(table.runs)
    summary = {"scenario": scenario.name, "duration": duration, "seeds": seeds, "tail_window": TAIL_WINDOW_S,
               "interval": {"level": LEVEL, "kind": "student t over seeds"},
               "rate_hz": {a: scenario.runtime.rate_of(a) for a in scenario.agent_ids}, "delays": table.delays,
               "losses": table.losses, "variants": table.variants, "engines": table.engines, "ideal": table.ideal,
               "baseline": table.baseline, "ideals": table.ideals, "baselines": table.baselines, "cells": table.cells,
               "runs": table.runs}
    (table.out / "sweep.json").write_text(json.dumps(_finite(summary), indent=2, allow_nan=False, default=str) + "\n")
    for metric, title in HEATMAPS.items():
        draw_heatmaps(table, metric, table.out / f"heatmap_{metric}.png", title=f"{scenario.name}: {title}")
    write_sweep_report(table, scenario, duration=duration, seeds=seeds)
