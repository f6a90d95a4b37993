"""Many virtual runs on the batched engine, in chunks that fit in memory; one run to a run directory.

:func:`analyse_runs` splits the runs into chunks (:func:`chunk_size`), runs each chunk with
:func:`~lftrack.agents.batch.engine.simulate_batch` and hands every run, analysed as a virtual run is
(:func:`~lftrack.agents.batch._analysis.analyse_batched`), to a callback, so a sweep keeps rows, not time series.
:func:`run_batch_to_dir` is ``lftrack run --virtual --engine batch``: the run directory of ``lftrack run --virtual``
(time series, metrics, figures, report, ``faults.json``) without the per-agent telemetry files, which the batched
engine does not write (it records only the ticks the merged time series needs).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from lftrack.agents.batch._analysis import analyse_batched
from lftrack.agents.batch.engine import leader_track, record_ticks, simulate_batch, ticks_of, unbatchable
from lftrack.agents.rundir import RunDir, require_fresh_telemetry, scenario_record
from lftrack.agents.runtime.results import (
    RunAnalysis,
    baseline_reference,
    ideal_reference,
    ideal_summary,
    merge_run,
)
from lftrack.scenarios import Scenario, network_spec
from lftrack.transport.faults import FaultModel

__all__ = ["MEMORY_BUDGET", "analyse_runs", "chunk_size", "run_batch_to_dir", "unbatchable"]

MEMORY_BUDGET = 400e6  # bytes of recorded signals and mailbox history per chunk
T = TypeVar("T")


def _grid(scenario: Scenario, duration: float) -> np.ndarray:
    return merge_run(scenario, {}, duration)["t"]  # the record grid every distributed run is merged onto


def chunk_size(scenario: Scenario, duration: float) -> int:
    """Runs per chunk: what one run records (signals at the merged ticks, mailbox ages) within the budget."""
    t = ticks_of(scenario, duration)
    rec = record_ticks(t, _grid(scenario, duration)).size
    n, dim = scenario.graph.n, scenario.dim
    slots = max(1, max(len(scenario.graph.neighbours(i)) for i in range(n))) + 1
    per_run = rec * n * dim * len(scenario.algorithm.recorded) * 8 + t.size * n * slots * 4
    return max(1, int(MEMORY_BUDGET // per_run))


def analyse_runs(scenario: Scenario, models: list[FaultModel], seeds: list[int],
                 on_run: Callable[[int, RunAnalysis, dict[str, int]], T], *, duration: float,
                 ideal: dict[str, np.ndarray] | None = None,
                 baseline: dict[str, np.ndarray] | None = None, chunk: int | None = None,
                 progress: Callable[[int], None] | None = None) -> list[T]:
    """``on_run(index, analysis, counts)`` for every run ``(models[i], seeds[i])``; returns what it returned, in
    order. ``counts``: the run's fault counters (``offered``, ``lost``, ``partitioned``, ``duplicated``, ``closed``)."""
    if len(models) != len(seeds):
        raise ValueError(f"one seed per fault model: {len(models)} models, {len(seeds)} seeds")
    why = unbatchable(scenario, models)
    if why:
        raise ValueError(f"{scenario.name} cannot run on the batched engine ({', '.join(why)}); use the agent runner")
    grid = _grid(scenario, duration)
    with np.errstate(all="ignore"):
        ideal = ideal_reference(scenario, duration) if ideal is None else ideal
        baseline = baseline_reference(scenario, duration) if baseline is None else baseline
        stats = ideal_summary(scenario, ideal)  # the same for every run
        track = leader_track(scenario, ticks_of(scenario, duration))
        size = chunk or chunk_size(scenario, duration)
        out: list[T] = []
        for start in range(0, len(models), size):
            part = slice(start, start + size)
            runs = simulate_batch(scenario, models[part], seeds[part], duration=duration, grid=grid, leader=track)
            for b, model in enumerate(models[part]):
                analysis = analyse_batched(scenario, runs, b, model, duration=duration, grid=grid, ideal=ideal,
                                           baseline=baseline, ideal_stats=stats)
                counts = {name: int(n[b]) for name, n in runs.faults.items()}
                out.append(on_run(start + b, analysis, counts))
            if progress is not None:
                progress(len(out))
    return out


def run_batch_to_dir(scenario: Scenario, out: Path, *, seed: int = 0, duration: float | None = None,
                     faults: FaultModel | None = None) -> dict[str, Any]:
    """One run on the batched engine → the run directory at ``out``. Returns the metrics."""
    out = Path(out)
    model = scenario.faults if faults is None else faults
    duration = float(duration or scenario.duration)
    require_fresh_telemetry(out)
    with RunDir(out, "virtual") as rundir:
        rundir.write_json("scenario.json", scenario_record(scenario))
        started = time.perf_counter()  # reporting only
        box: list[RunAnalysis] = []
        analyse_runs(scenario, [model], [seed], lambda i, a, c: box.append(a), duration=duration)
        wall = time.perf_counter() - started
        (analysis,) = box
        rundir.write_json("faults.json", {"model": network_spec(model), "seed": seed, "engine": "batch"})
        extra = {"virtual": {"engine": "batch", "seed": seed, "wall_s": wall,
                             "speedup": duration / wall if wall > 0 else None}}
        dt = analysis.metrics["ideal"]["dt"]
        sections = {"Engine": "Batched engine (lftrack.agents.batch): the agents' algebra on arrays, no per-agent "
                              "telemetry files; random faults are drawn from the engine's own streams.",
                    "Ideal overlay": f"Dashed grey: the ideal graph with Euler at dt = {dt:g} s (the agents' tick)."}
        return rundir.write_results(analysis.ts, analysis.meta, ideal=analysis.ideal, metrics=analysis.metrics,
                                    extra_metrics=extra, extra_sections=sections)
