"""``lftrack sweep``: where does a design break? The delay × loss grid in virtual time, in parallel.

Every cell replaces the scenario's network by one constant delay (s) and one Bernoulli loss probability
on every link, and runs ``seeds`` virtual runs (seeds ``0 .. seeds-1``) in worker processes (spawn). Each run
is analysed by :func:`~lftrack.agents.runtime.results.analyse_run`, like every run directory; its row holds:

- ``tail_error``: steady tracking error, max over followers and the tail window
  (:data:`~lftrack.agents.analysis.metrics.TAIL_WINDOW_S`) of ``|x_i - x0|`` (``metrics["tracking"]["tail_max"]``);
- ``d_growth``: growth of ``max_i d_i`` over the same window (the discrete-time drift of the adaptive gain);
- ``diverged``: a non-finite state, estimate or message (``RunAnalysis.diverged``; marked, not crashed);
- ``warnings``: the codes of the run's health warnings (``metrics["health"]``, ``;``-separated, empty when fine).

Cells average over seeds; ``ratio_to_ideal`` divides by the same quantity of the ideal graph run with Euler
at the agents' tick (computed once, shared by every run). Writes ``sweep.csv`` (one row per run),
``sweep.json`` (grid, cells, runs, ideal) and the heat maps ``heatmap_tail_error.png``,
``heatmap_ratio_to_ideal.png``, ``heatmap_d_growth.png`` (diverged cells hatched, cells with warnings marked
with a red triangle), and ``report.md`` (:mod:`lftrack.agents.sweep_report`).
"""

from __future__ import annotations

import csv
import json
import math
import multiprocessing
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lftrack.agents.analysis.health import baseline_name
from lftrack.agents.analysis.metrics import TAIL_WINDOW_S, compute_metrics
from lftrack.agents.progress import Progress
from lftrack.agents.rundir import RunDir
from lftrack.agents.runtime.results import analyse_run, baseline_reference, ideal_reference, ideal_summary
from lftrack.agents.runtime.virtual import simulate_virtual
from lftrack.scenarios import Scenario
from lftrack.transport.faults import Bernoulli, Constant, FaultModel, LinkFaults

__all__ = ["HEATMAPS", "SweepTable", "run_cell", "sweep"]

HEATMAPS = {"tail_error": f"steady tracking error max|x_i - x0| (last {TAIL_WINDOW_S:g} s)",
            "ratio_to_ideal": "tail error / ideal graph (same tick)",
            "d_growth": f"growth of max d_i (last {TAIL_WINDOW_S:g} s)"}
_RUN_COLUMNS = ("delay", "loss", "seed", "tail_error", "d_growth", "diverged", "loss_measured", "warnings", "status")


@dataclass(frozen=True)
class SweepTable:
    """The result of :func:`sweep`: per-run rows, per-cell means, the ideal reference and the files."""

    delays: list[float]
    losses: list[float]
    runs: list[dict[str, Any]]
    cells: list[dict[str, Any]]
    ideal: dict[str, Any]
    out: Path
    baseline: dict[str, Any] = field(default_factory=dict)  # the no-observer baseline, ideal graph, same tick

    def grid(self, metric: str) -> np.ndarray:
        """``metric`` per cell as an array ``(len(delays), len(losses))`` (NaN where a cell diverged)."""
        out = np.full((len(self.delays), len(self.losses)), np.nan)
        for cell in self.cells:
            value = cell[metric]
            out[self.delays.index(cell["delay"]), self.losses.index(cell["loss"])] = np.nan if value is None else value
        return out


def _fault_model(delay: float, loss: float) -> FaultModel:
    return FaultModel(default=LinkFaults(delay=Constant(delay), loss=Bernoulli(loss)))


def run_cell(scenario: Scenario, delay: float, loss: float, seed: int, duration: float,
             ideal: dict[str, np.ndarray] | None = None,
             baseline: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """One virtual run of the grid (in a worker process); never raises for a diverging run.

    ``ideal`` is the ideal run of the same tick (:func:`ideal_reference`), ``baseline`` the no-observer baseline
    (:func:`baseline_reference`); each is computed here when not given.
    """
    row: dict[str, Any] = {"delay": delay, "loss": loss, "seed": seed, "tail_error": None, "d_growth": None,
                           "diverged": False, "loss_measured": None, "warnings": "", "status": "ok"}
    try:
        result = simulate_virtual(scenario, seed=seed, duration=duration, faults=_fault_model(delay, loss),
                                  progress=False)
    except Exception as exc:  # a worker reports, the sweep goes on
        return {**row, "diverged": True, "status": f"error: {type(exc).__name__}: {exc}"}
    stats = result.fault_statistics
    row["loss_measured"] = stats.lost / stats.offered if stats.offered else None
    with np.errstate(all="ignore"):  # |x_i - x0| may overflow: then the run is marked diverged
        if ideal is None:
            ideal = ideal_reference(scenario, duration)
        analysis = analyse_run(scenario, result.records, duration=duration, kind="virtual", ideal=ideal,
                               faults=result.model, baseline=baseline)
    row["warnings"] = ";".join(w["code"] for w in analysis.metrics["health"]["warnings"])
    row["warning_messages"] = [w["message"] for w in analysis.metrics["health"]["warnings"]]
    if analysis.diverged:
        row.update(diverged=True, status="diverged (non-finite values)")
        return row
    metrics = analysis.metrics
    row["tail_error"] = metrics["tracking"]["tail_max"]
    if "d" in metrics:
        row["d_growth"] = max(metrics["d"]["growth_last_tail"])
    return row


def _mean(values: list[Any]) -> float | None:
    good = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(good)) if good and len(good) == len(values) else None


def _cells(runs: list[dict[str, Any]], delays: list[float], losses: list[float],
           ideal: dict[str, Any]) -> list[dict[str, Any]]:
    cells = []
    for d in delays:
        for p in losses:
            mine = [r for r in runs if r["delay"] == d and r["loss"] == p]
            tail = _mean([r["tail_error"] for r in mine])
            ratio = None if tail is None or not ideal["tail_error"] else tail / ideal["tail_error"]
            d_growth = _mean([r["d_growth"] for r in mine])
            cells.append({"delay": d, "loss": p, "seeds": len(mine), "tail_error": tail, "ratio_to_ideal": ratio,
                          "d_growth": d_growth,
                          "diverged": sum(bool(r["diverged"]) for r in mine),
                          "warnings": sum(bool(r.get("warnings")) for r in mine),
                          "warning_codes": sorted({c for r in mine for c in (r.get("warnings") or "").split(";") if c}),
                          "loss_measured": _mean([r["loss_measured"] for r in mine])})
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
          out: Path, duration: float | None = None) -> SweepTable:
    """Run the ``delays × losses`` grid (``seeds`` runs per cell, ``jobs`` processes); write the files to ``out``."""
    for name, count in (("seeds", seeds), ("jobs", jobs)):
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {count!r}")
    if not delays or not losses:
        raise ValueError("give at least one delay and one loss probability")
    for d in delays:  # refuses a bad grid before any work is done: delays finite >= 0, losses in [0, 1]
        _fault_model(d, 0.0)
    for p in losses:
        _fault_model(0.0, p)
    if duration is not None and not (isinstance(duration, int | float) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a finite number > 0, got {duration!r}")
    delays, losses = [float(d) for d in delays], [float(p) for p in losses]
    duration = float(duration or scenario.duration)
    with RunDir(Path(out), "sweep") as rundir:  # status.json: running, then complete, interrupted or failed
        return _sweep(scenario, delays, losses, seeds=seeds, jobs=jobs, out=rundir.path, duration=duration)


def _sweep(scenario: Scenario, delays: list[float], losses: list[float], *, seeds: int, jobs: int, out: Path,
           duration: float) -> SweepTable:
    with np.errstate(all="ignore"):
        ideal_ts = ideal_reference(scenario, duration)
        baseline_ts = baseline_reference(scenario, duration)
    ideal = _ideal(scenario, ideal_ts)
    tasks = [(d, p, s) for d in delays for p in losses for s in range(seeds)]
    runs: list[dict[str, Any]] = []
    with Progress(len(tasks), f"sweep {scenario.name}") as bar:
        if jobs == 1:
            for d, p, s in tasks:
                runs.append(run_cell(scenario, d, p, s, duration, ideal_ts, baseline_ts))
                bar.update(len(runs))
        else:
            with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
                futures = [pool.submit(run_cell, scenario, d, p, s, duration, ideal_ts, baseline_ts)
                           for d, p, s in tasks]
                try:
                    for future in as_completed(futures):
                        runs.append(future.result())
                        bar.update(len(runs))
                except BaseException:  # interrupted: start no more cells
                    pool.shutdown(wait=False, cancel_futures=True)
                    raise
    runs.sort(key=lambda r: (delays.index(r["delay"]), losses.index(r["loss"]), r["seed"]))
    table = SweepTable(delays, losses, runs, _cells(runs, delays, losses, ideal), ideal, out,
                       _baseline(scenario, baseline_ts))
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
    with open(table.out / "sweep.csv", "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=_RUN_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(table.runs)
    summary = {"scenario": scenario.name, "duration": duration, "seeds": seeds, "tail_window": TAIL_WINDOW_S,
               "rate_hz": {a: scenario.runtime.rate_of(a) for a in scenario.agent_ids}, "delays": table.delays,
               "losses": table.losses, "ideal": table.ideal, "baseline": table.baseline, "cells": table.cells,
               "runs": table.runs}
    (table.out / "sweep.json").write_text(json.dumps(_finite(summary), indent=2, allow_nan=False, default=str) + "\n")
    for metric, title in HEATMAPS.items():
        heatmap(table.grid(metric), table.delays, table.losses, table.out / f"heatmap_{metric}.png",
                title=f"{scenario.name}: {title}",
                diverged=[[c["diverged"] > 0 for c in table.cells if c["delay"] == d] for d in table.delays],
                warned=[[c["warnings"] > 0 for c in table.cells if c["delay"] == d] for d in table.delays])
    from lftrack.agents.sweep_report import write_sweep_report

    write_sweep_report(table, scenario, duration=duration, seeds=seeds)


def heatmap(values: np.ndarray, delays: list[float], losses: list[float], path: Path, *, title: str,
            diverged: list[list[bool]], warned: list[list[bool]] | None = None) -> Path:
    """One annotated heat map: rows are delays, columns loss probabilities; diverged cells hatched grey, cells
    whose runs have health warnings marked with a red triangle in the corner."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(1.2 * len(losses) + 2.5, 0.8 * len(delays) + 1.8))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    masked = np.ma.masked_invalid(values)
    ax.set_facecolor("0.8")
    image = ax.imshow(masked, cmap="viridis", aspect="auto", origin="lower")
    fig.colorbar(image, ax=ax)
    low, high = (float(masked.min()), float(masked.max())) if masked.count() else (0.0, 0.0)
    for i, j in np.ndindex(*values.shape):
        if diverged[i][j]:
            ax.add_patch(_hatch(i, j))
            ax.text(j, i, "diverged", ha="center", va="center", fontsize=8, color="black")
        elif np.isfinite(values[i, j]):
            dark = high > low and (values[i, j] - low) / (high - low) < 0.5  # viridis is dark at the bottom
            ax.text(j, i, f"{values[i, j]:.3g}", ha="center", va="center", fontsize=8,
                    color="white" if dark else "black")
        if warned is not None and warned[i][j]:
            ax.plot(j + 0.36, i + 0.3, marker="^", color="red", markeredgecolor="white", ms=8, ls="none")
    ax.set_xticks(range(len(losses)), [f"{p:g}" for p in losses])
    ax.set_yticks(range(len(delays)), [f"{d:g}" for d in delays])
    ax.set_xlabel("loss probability (Bernoulli, every link)")
    ax.set_ylabel("delay, s (constant, every link)")
    marked = warned is not None and any(any(row) for row in warned)
    ax.set_title(title + ("\n(red triangle: health warnings, see report.md)" if marked else ""), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def _hatch(i: int, j: int) -> Any:
    from matplotlib.patches import Rectangle

    return Rectangle((j - 0.5, i - 0.5), 1, 1, facecolor="0.8", hatch="//", edgecolor="0.4")
