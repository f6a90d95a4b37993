"""The batched engine against the agent runner, as ratios measured in one command (issue 12).

    python bench/batch_engine.py                    # paper-first-order, 200 Hz, 60 s; ~5-15 min on 2 busy cores
    python bench/batch_engine.py --quick            # 10 s runs, 20 seeds, a 2 x 2 x 2 sweep: checks the script

Measures, on the paper's first-order scenario at 200 Hz (every agent), in this order:

1. the agent runner (``simulate_virtual``: real cores, codec, memory bus) on one run: simulated s per wall s;
2. the batched engine on the same run (engine only, then with the analysis of ``analyse_run``);
3. the batched engine on a batch of ``--seeds`` runs (20 ms delay, 10 % Bernoulli loss, one seed each):
   aggregated simulated s per wall s, engine only and with the analysis;
4. ``lftrack sweep`` of ``5 delays x 5 losses x 10 seeds`` with ``--jobs 2`` (batched engine, analysis, heat maps,
   report), and what the agent runner would take for the same runs at the speed measured in 1 (extrapolated).

Every speed is also given as a ratio to the agent runner of step 1, and the load average is printed before and
after: the machine may be shared, absolute times then inflate, ratios much less.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from lftrack import scenarios
from lftrack.agents.batch import analyse_runs, simulate_batch
from lftrack.agents.runtime.results import merge_run
from lftrack.agents.runtime.virtual import simulate_virtual
from lftrack.agents.sweep import sweep
from lftrack.transport.faults import Bernoulli, Constant, FaultModel, LinkFaults

DELAYS = [0.0, 0.01, 0.02, 0.05, 0.1]
LOSSES = [0.0, 0.1, 0.2, 0.3, 0.5]


def _load() -> str:
    return "/".join(f"{x:.2f}" for x in os.getloadavg())


def _timed(fn):  # type: ignore[no-untyped-def]
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=60.0, help="simulated s per run (default 60)")
    ap.add_argument("--seeds", type=int, default=100, help="runs in the batch of step 3 (default 100)")
    ap.add_argument("--sweep-seeds", type=int, default=10, help="seeds per cell of the sweep (default 10)")
    ap.add_argument("--quick", action="store_true", help="10 s runs, 20 seeds, a 2 x 2 x 2 sweep")
    args = ap.parse_args(argv)
    delays, losses, sweep_seeds = DELAYS, LOSSES, args.sweep_seeds
    if args.quick:
        args.duration, args.seeds, delays, losses, sweep_seeds = 10.0, 20, DELAYS[:2], LOSSES[:2], 2
    base = scenarios.load("paper-first-order")
    sc = dataclasses.replace(base, runtime=dataclasses.replace(base.runtime, rate_hz=200.0, rates={}, jitter=0.0),
                             faults=FaultModel.none())
    T = args.duration
    grid = merge_run(sc, {}, T)["t"]
    print(f"environment: python {platform.python_version()}, numpy {np.__version__}, {platform.platform()}, "
          f"{os.cpu_count()} cpus; load average (1/5/15 min) at start {_load()}", file=sys.stderr)
    rows: list[tuple[str, float, float]] = []  # what, simulated s, wall s

    wall, _ = _timed(lambda: simulate_virtual(sc, seed=0, duration=T, progress=False))
    rows.append(("agent runner, 1 run", T, wall))
    agent_speed = T / wall
    wall, _ = _timed(lambda: simulate_batch(sc, [FaultModel()], [0], duration=T, grid=grid))
    rows.append(("batched engine, 1 run (engine)", T, wall))
    wall, _ = _timed(lambda: analyse_runs(sc, [FaultModel()], [0], lambda i, a, c: None, duration=T))
    rows.append(("batched engine, 1 run (+ analysis, ideal and baseline references)", T, wall))
    lossy = FaultModel(default=LinkFaults(delay=Constant(0.02), loss=Bernoulli(0.1)))
    seeds = list(range(args.seeds))
    wall, _ = _timed(lambda: simulate_batch(sc, [lossy] * len(seeds), seeds, duration=T, grid=grid))
    rows.append((f"batched engine, {len(seeds)} seeds, 20 ms + 10 % loss (engine)", T * len(seeds), wall))
    wall, _ = _timed(lambda: analyse_runs(sc, [lossy] * len(seeds), seeds, lambda i, a, c: None, duration=T))
    rows.append((f"batched engine, {len(seeds)} seeds (+ analysis of every run)", T * len(seeds), wall))
    n_runs = len(delays) * len(losses) * sweep_seeds
    with tempfile.TemporaryDirectory() as tmp:
        wall, table = _timed(lambda: sweep(sc, delays, losses, seeds=sweep_seeds, jobs=2, out=Path(tmp), duration=T))
    engines = sorted(set(table.engines.values()))
    rows.append((f"lftrack sweep {len(delays)}x{len(losses)}x{sweep_seeds} = {n_runs} runs, --jobs 2 "
                 f"(engine {', '.join(engines)}; files and heat maps)", T * n_runs, wall))

    print(f"\npaper-first-order, every agent at 200 Hz, {T:g} s per run; load average at the end {_load()}\n")
    print("| what | simulated s | wall s | sim s / wall s | vs agent runner |")
    print("|---|---|---|---|---|")
    for what, sim, w in rows:
        print(f"| {what} | {sim:g} | {w:.2f} | {sim / w:.1f} | {sim / w / agent_speed:.1f}x |")
    est = n_runs * T / agent_speed / 2
    print(f"\nthe same sweep on the agent runner, extrapolated from row 1 on 2 processes: ~{est:.0f} s "
          f"({est / rows[-1][2]:.1f}x the batched sweep)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
