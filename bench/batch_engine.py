"""The batched engine against the agent runner, as ratios measured in one command (issue 12).

    python bench/batch_engine.py                    # paper-first-order, 200 Hz, 60 s; ~5-15 min on 2 busy cores
    python bench/batch_engine.py --quick            # 10 s runs, 20 seeds, a 2 x 2 x 2 sweep: checks the script

Measures, on the paper's first-order scenario at 200 Hz (every agent), in this order:

0. the batched engine's compiled loops loaded (``engine.warm_up``): compiled on a machine's first use (~10-20 s,
   then cached on disk), loaded from the cache after that; printed, not in the table;
1. the agent runner (``simulate_virtual``: real cores, codec, memory bus) on one run: simulated s per wall s;
2. the batched engine on the same run (engine only, then with the analysis of ``analyse_run``);
3. the batched engine on a batch of ``--seeds`` runs (20 ms delay, 10 % Bernoulli loss, one seed each):
   aggregated simulated s per wall s, engine only and with the analysis;
4. ``lftrack sweep`` of ``5 delays x 5 losses x 10 seeds`` with ``--jobs 2`` (batched engine, analysis, heat maps,
   report), and what the agent runner would take for the same runs at the speed measured in 1 (extrapolated).

Every speed is given in CPU time (this process and the sweep's worker processes: what a shared machine inflates
least) and in wall time, each also as a ratio to the agent runner of step 1 measured the same way; the load average
is printed before and after.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from lftrack import scenarios
from lftrack.agents.batch import analyse_runs, engine, simulate_batch
from lftrack.agents.runtime.results import merge_run
from lftrack.agents.runtime.virtual import simulate_virtual
from lftrack.agents.sweep import sweep
from lftrack.transport.faults import Bernoulli, Constant, FaultModel, LinkFaults

DELAYS = [0.0, 0.01, 0.02, 0.05, 0.1]
LOSSES = [0.0, 0.1, 0.2, 0.3, 0.5]


def _load() -> str:
    return "/".join(f"{x:.2f}" for x in os.getloadavg())


def _cpu() -> float:
    """CPU seconds of this process and its finished children (the sweep's workers)."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _timed(fn):  # type: ignore[no-untyped-def]
    """``(wall s, cpu s, result)``: CPU time is what a shared machine inflates least."""
    wall, cpu = time.perf_counter(), _cpu()
    out = fn()
    return time.perf_counter() - wall, _cpu() - cpu, out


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
    rows: list[tuple[str, float, float, float]] = []  # what, simulated s, wall s, cpu s

    def measure(what: str, sim: float, fn) -> object:  # type: ignore[no-untyped-def]
        wall, cpu, out = _timed(fn)
        rows.append((what, sim, wall, cpu))
        print(f"{what}: wall {wall:.2f} s, cpu {cpu:.2f} s, load {_load()}", file=sys.stderr)
        return out

    was_cached = not engine.to_compile([sc])
    wall, cpu, _ = _timed(lambda: engine.warm_up(sc))
    print(f"batched engine's loops {'loaded from the disk cache' if was_cached else 'compiled (first use here)'}: "
          f"wall {wall:.2f} s, cpu {cpu:.2f} s (not in the table)", file=sys.stderr)
    measure("agent runner, 1 run", T, lambda: simulate_virtual(sc, seed=0, duration=T, progress=False))
    measure("batched engine, 1 run (engine)", T,
            lambda: simulate_batch(sc, [FaultModel()], [0], duration=T, grid=grid))
    measure("batched engine, 1 run (+ analysis, ideal and baseline references)", T,
            lambda: analyse_runs(sc, [FaultModel()], [0], lambda i, a, c: None, duration=T))
    lossy = FaultModel(default=LinkFaults(delay=Constant(0.02), loss=Bernoulli(0.1)))
    seeds = list(range(args.seeds))
    measure(f"batched engine, {len(seeds)} seeds, 20 ms + 10 % loss (engine)", T * len(seeds),
            lambda: simulate_batch(sc, [lossy] * len(seeds), seeds, duration=T, grid=grid))
    measure(f"batched engine, {len(seeds)} seeds (+ analysis of every run)", T * len(seeds),
            lambda: analyse_runs(sc, [lossy] * len(seeds), seeds, lambda i, a, c: None, duration=T))
    n_runs = len(delays) * len(losses) * sweep_seeds
    with tempfile.TemporaryDirectory() as tmp:
        table = measure(f"lftrack sweep {len(delays)}x{len(losses)}x{sweep_seeds} = {n_runs} runs, --jobs 2 "
                        "(batched engine, analysis, files, heat maps)", T * n_runs,
                        lambda: sweep(sc, delays, losses, seeds=sweep_seeds, jobs=2, out=Path(tmp), duration=T))
    assert set(table.engines.values()) == {"batch"}  # type: ignore[attr-defined]
    _, _, agent_wall, agent_cpu = rows[0]
    print(f"\npaper-first-order, every agent at 200 Hz, {T:g} s per run; load average at the end {_load()}\n")
    print("| what | simulated s | CPU s | sim s / CPU s | vs agent runner (CPU) | wall s | sim s / wall s | "
          "vs agent runner (wall) |")
    print("|---|---|---|---|---|---|---|---|")
    for what, sim, wall, cpu in rows:
        print(f"| {what} | {sim:g} | {cpu:.2f} | {sim / cpu:.1f} | {sim / cpu / (T / agent_cpu):.1f}x | {wall:.2f} | "
              f"{sim / wall:.1f} | {sim / wall / (T / agent_wall):.1f}x |")
    est = n_runs * agent_wall / 2
    print(f"\nthe same sweep on the agent runner, extrapolated from row 1 on 2 processes: ~{est:.0f} s wall "
          f"({est / rows[-1][2]:.1f}x the batched sweep)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
