"""The batched engine's per-run analysis against its engine time, in one command (issue 12).

    python bench/batch_analysis.py [LABEL]    # 100 runs of paper-first-order at 200 Hz, 60 s, 20 ms + 10 % loss

Prints the CPU seconds of one ``analyse_runs`` (engine + the analysis of every run), of the engine alone, the
analysis per run, and the aggregated simulated s per CPU s. Run it on two checkouts one after the other to compare
(BENCHMARKS.md, "Batched engine").
"""

from __future__ import annotations

import dataclasses
import sys
import time
from typing import Any

import lftrack.agents.batch.runner as runner
from lftrack import scenarios
from lftrack.agents.batch import analyse_runs
from lftrack.agents.runtime.results import baseline_reference, ideal_reference
from lftrack.transport.faults import Bernoulli, Constant, FaultModel, LinkFaults

DURATION, RUNS = 60.0, 100


def main() -> None:
    base = scenarios.load("paper-first-order")
    sc = dataclasses.replace(base, runtime=dataclasses.replace(base.runtime, rate_hz=200.0, rates={}, jitter=0.0),
                             faults=FaultModel.none())
    models = [FaultModel(default=LinkFaults(delay=Constant(0.02), loss=Bernoulli(0.1)))] * RUNS
    ideal, baseline = ideal_reference(sc, DURATION), baseline_reference(sc, DURATION)
    engine = [0.0]
    simulate = runner.simulate_batch

    def timed(*args: Any, **kwargs: Any) -> Any:
        started = time.process_time()
        out = simulate(*args, **kwargs)
        engine[0] += time.process_time() - started
        return out

    runner.simulate_batch = timed  # the engine's share of the CPU time
    started = time.process_time()
    analyse_runs(sc, models, list(range(RUNS)), lambda i, a, c: None, duration=DURATION, ideal=ideal,
                 baseline=baseline)
    total = time.process_time() - started
    label = sys.argv[1] if len(sys.argv) > 1 else "this checkout"
    print(f"{label}: CPU s total {total:.2f}, engine {engine[0]:.2f}, analysis {total - engine[0]:.2f} "
          f"({(total - engine[0]) / RUNS * 1e3:.1f} ms per run); aggregated simulated s / CPU s "
          f"{DURATION * RUNS / total:.0f}")


if __name__ == "__main__":
    main()
