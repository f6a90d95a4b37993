"""CPU µs per tick of the batched engine, for A/B runs of an engine change (issue 12).

    python bench/batch_tick.py [--duration 20] [--batch 1 100] [--tick both]

The paper's first-order scenario, every agent at 200 Hz, explicit sgn step; B = 1 fault-free, larger B with 20 ms
delay and 10 % Bernoulli loss (one seed per run). Prints, per B, CPU s of ``simulate_batch``, µs per tick and the
aggregated simulated s per CPU s. Run it alternately on the two versions being compared, in one shell;
``--tick both`` alternates the compiled tick and the numpy tick (``simulate_batch(compiled=...)``) in this process.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

from lftrack import scenarios
from lftrack.agents.batch import simulate_batch
from lftrack.agents.batch.engine import ticks_of, warm_up
from lftrack.agents.runtime.results import merge_run
from lftrack.transport.faults import Bernoulli, Constant, FaultModel, LinkFaults


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="simulated s per run (default 20)")
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 100], help="batch sizes (default 1 100)")
    ap.add_argument("--tick", choices=("compiled", "numpy", "both"), default="compiled",
                    help="the tick's form (default compiled; both: alternated, three times)")
    args = ap.parse_args(argv)
    base = scenarios.load("paper-first-order")
    sc = dataclasses.replace(base, runtime=dataclasses.replace(base.runtime, rate_hz=200.0, rates={}, jitter=0.0),
                             faults=FaultModel.none())
    T = args.duration
    grid, ticks = merge_run(sc, {}, T)["t"], ticks_of(sc, T).size
    lossy = FaultModel(default=LinkFaults(delay=Constant(0.02), loss=Bernoulli(0.1)))
    warm_up(sc)  # the compiled loops loaded (or compiled) first: not in the first row
    forms = {"compiled": [True], "numpy": [False], "both": [True, False] * 3}[args.tick]
    for B in args.batch:
        models = [FaultModel()] if B == 1 else [lossy] * B
        for compiled in forms:
            cpu = time.process_time()
            simulate_batch(sc, models, list(range(B)), duration=T, grid=grid, compiled=compiled)
            cpu = time.process_time() - cpu
            print(f"B = {B}, {'compiled' if compiled else 'numpy'} tick: {cpu:.3f} CPU s, {cpu / ticks * 1e6:.1f} µs "
                  f"per tick, {T * B / cpu:.0f} simulated s per CPU s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
