"""The runs of a sweep: on the batched engine where it applies, else on the agent runner; in worker processes.

Both paths turn a run into the same row (:func:`row_of`: the tail error, the growth of ``d``, divergence, warnings
and the measured loss, from :func:`~lftrack.agents.runtime.results.analyse_run`'s metrics).
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from typing import Any

import numpy as np

from lftrack.agents.runtime.results import RunAnalysis
from lftrack.scenarios import Scenario
from lftrack.transport.faults import Bernoulli, Constant, FaultModel, LinkFaults

__all__ = ["ENGINES", "choose_engine", "fault_model", "row_of", "run_tasks"]

ENGINES = ("auto", "batch", "agents")
Task = tuple[float, float, int]  # delay, loss, seed


def fault_model(delay: float, loss: float) -> FaultModel:
    """A sweep cell's network: one constant delay and one Bernoulli loss on every directed link."""
    return FaultModel(default=LinkFaults(delay=Constant(delay), loss=Bernoulli(loss)))


def empty_row(delay: float, loss: float, seed: int) -> dict[str, Any]:
    return {"delay": delay, "loss": loss, "seed": seed, "tail_error": None, "d_growth": None, "diverged": False,
            "loss_measured": None, "warnings": "", "status": "ok"}


def row_of(row: dict[str, Any], analysis: RunAnalysis, offered: int, lost: int) -> dict[str, Any]:
    """Fill a sweep row from one run's analysis and its fault counters."""
    row["loss_measured"] = lost / offered if offered else None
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


def choose_engine(scenario: Scenario, engine: str) -> tuple[str, str]:
    """``(engine, why)``: the engine a sweep of ``scenario`` uses, and why not the batched one when it falls back."""
    from lftrack.agents.batch import unbatchable

    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    if engine == "agents":
        return "agents", "asked for"
    why = unbatchable(scenario, [fault_model(0.0, 0.0)])
    if why and engine == "batch":
        raise ValueError(f"{scenario.name} cannot run on the batched engine ({', '.join(why)}); use --engine agents")
    return ("agents", ", ".join(why)) if why else ("batch", "")


def _batch_part(scenario: Scenario, tasks: list[Task], duration: float, ideal: dict[str, np.ndarray],
                baseline: dict[str, np.ndarray] | None) -> list[dict[str, Any]]:
    """Rows of ``tasks`` on the batched engine (one worker's share)."""
    from lftrack.agents.batch import analyse_runs

    def on_run(i: int, analysis: RunAnalysis, counts: dict[str, int]) -> dict[str, Any]:
        d, p, s = tasks[i]
        return {**row_of(empty_row(d, p, s), analysis, counts["offered"], counts["lost"]), "engine": "batch"}

    return analyse_runs(scenario, [fault_model(d, p) for d, p, _ in tasks], [s for _, _, s in tasks], on_run,
                        duration=duration, ideal=ideal, baseline=baseline)


def run_tasks(scenario: Scenario, tasks: list[Task], *, engine: str, jobs: int, duration: float,
              ideal: dict[str, np.ndarray], baseline: dict[str, np.ndarray] | None,
              progress: Callable[[int], None]) -> list[dict[str, Any]]:
    """Every task's row; ``jobs`` worker processes (spawn) share the tasks (in equal slices on the batched engine)."""
    from lftrack.agents.sweep import run_cell

    rows: list[dict[str, Any]] = []
    if engine == "batch":
        parts = [tasks[j::jobs] for j in range(jobs) if tasks[j::jobs]]
        if len(parts) == 1:
            rows = _batch_part(scenario, tasks, duration, ideal, baseline)
            progress(len(rows))
            return rows
        from lftrack.agents.batch.engine import warm_up

        warm_up(scenario)  # the workers load the compiled loops from the disk cache instead of compiling them
        with ProcessPoolExecutor(len(parts), mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(_batch_part, scenario, part, duration, ideal, baseline) for part in parts]
            with _cancelled_on_interrupt(pool):
                for future in as_completed(futures):
                    rows += future.result()
                    progress(len(rows))
        return rows
    if jobs == 1:
        for d, p, s in tasks:
            rows.append({**run_cell(scenario, d, p, s, duration, ideal, baseline), "engine": "agents"})
            progress(len(rows))
        return rows
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(run_cell, scenario, d, p, s, duration, ideal, baseline) for d, p, s in tasks]
        with _cancelled_on_interrupt(pool):
            for future in as_completed(futures):
                rows.append({**future.result(), "engine": "agents"})
                progress(len(rows))
    return rows


@contextmanager
def _cancelled_on_interrupt(pool: ProcessPoolExecutor) -> Iterator[None]:
    """Interrupted (or a cell failed): start no more cells."""
    try:
        yield
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
