"""How many agents one 2-core machine holds at 50 Hz: agent hosts (K agents per process) vs a process per agent.

A random connected graph of N followers (a seeded spanning tree plus N/2 chords) and the leader, every agent at
50 Hz, speed 1. For each (N, K): the share of ticks on time (tick started within half a period of its slot, skipped
slots count as late; metrics.json ``network.agents.*.on_time_fraction``, weighted by slots), the worst agent's, the
age of the neighbours' values each tick used (``network.message_age_s``, simulated = wall s here), and
the CPU the agent processes used while the run went on (user + system, sampled from /proc, start-up and shutdown
left out) in cores, per agent per simulated second and per tick, and in all (start-up included). The
process-per-agent baseline (K = 1) runs in the same command, so results compare as ratios.
For each K the largest N tried with >= 98% of ticks on time is reported (every N given is run). The hosts'
agents are grouped as the launcher groups them (neighbours together, ``grouping.py``); ``--grouping order`` takes
them in scenario order instead, ``both`` runs each N both ways, one after the other. ``--repeat R`` runs each N R
times and judges the largest N by the median (whole runs on a shared machine swing by several percent).

    python bench/agent_host.py [--duration 10] [--baseline 26] [--hosts 2:50,100,150 --hosts 0:100,200]
        [--grouping graph|order|both] [--repeat R]
        --hosts K:N1,N2,...   K agents per process (0: "auto", one host per core), follower counts to try
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import tempfile
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

from ticks import _dump, measure

from lftrack import scenarios
from lftrack.agents.runtime.grouping import cut, traffic
from lftrack.agents.runtime.host import host_groups


def random_scenario(tmp: Path, followers: int, rate: float = 50.0) -> scenarios.Scenario:
    data = tomllib.loads(Path(scenarios.shipped()["paper-first-order"]).read_text())
    data["name"] = f"random-{followers}"
    data["runtime"] = {"rate_hz": rate}
    data["graph"] = {"builder": "random", "followers": followers, "extra_edges": followers // 2, "seed": 1,
                     "leader_to": [1]}
    data["initial"] = {"x": [0.0] + [float((i % 7) - 3) for i in range(followers)]}
    path = tmp / f"random-{followers}.toml"
    path.write_text(_dump(data))
    return scenarios.load(path)


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


_TICK = os.sysconf("SC_CLK_TCK")


def _live_children_cpu() -> float:
    """CPU seconds (user + system) used so far by the live child processes of this one (the agents)."""
    me, total = str(os.getpid()), 0.0
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if fields[1] == me:  # ppid; utime, stime are fields 14 and 15 of stat (11, 12 after the name)
            total += (int(fields[11]) + int(fields[12])) / _TICK
    return total


class _Sampler(threading.Thread):
    """(epoch s, children's CPU s) every ``every`` s while a run goes on, for the CPU rate of its steady part."""

    def __init__(self, every: float = 0.5) -> None:
        super().__init__(daemon=True)
        self.every, self.samples, self.done = every, [], threading.Event()

    def run(self) -> None:
        while not self.done.wait(self.every):
            self.samples.append((time.time(), _live_children_cpu()))

    def rate(self, start: float, end: float) -> float:
        """CPU s per wall s between ``start`` and ``end`` (epoch s), from the samples closest inside."""
        inside = [(t, c) for t, c in self.samples if start <= t <= end]
        if len(inside) < 2:
            return float("nan")
        (t1, c1), (t2, c2) = inside[0], inside[-1]
        return (c2 - c1) / (t2 - t1)


def one(tmp: Path, followers: int, per_process: int | str, duration: float, grouping: str = "graph",
        repeat: int = 0) -> dict[str, Any]:
    scenario = random_scenario(tmp, followers)
    links = traffic(scenario)
    groups = host_groups(scenario.agent_ids, per_process, links=links if grouping == "graph" else None)
    load = os.getloadavg()[0]
    cpu, wall = _children_cpu(), time.monotonic()
    sampler = _Sampler()
    sampler.start()
    out = tmp / f"n{followers}-k{per_process}-{grouping}-{repeat}"
    try:
        row = measure(scenario, out, duration, groups=groups)
    finally:
        sampler.done.set()
    cpu, wall = _children_cpu() - cpu, time.monotonic() - wall
    t0 = json.loads((out / "metrics.json").read_text())["launcher"]["t0"]
    steady = sampler.rate(t0 + 1.0, t0 + duration - 0.5)  # the run itself, without start-up and shutdown
    ticks_per_s = row["achieved_ratio"] * row["agents"] * row["rate_hz"]
    return {**row, "followers": followers, "per_process": per_process, "processes": len(groups), "grouping": grouping,
            "messages_between_hosts": cut(groups, links) / sum(links.values()),
            "cpu_s_total": cpu, "wall_s": wall, "cpu_rate": steady,
            "cpu_per_agent_per_sim_s": steady / row["agents"], "cpu_us_per_tick": 1e6 * steady / ticks_per_s,
            "load_before": load, "load_after": os.getloadavg()[0]}


def _ms(seconds: float | None) -> str:
    return "-" if seconds is None else f"{1e3 * seconds:.1f}"


def _print(row: dict[str, Any]) -> None:
    print(f"| {row['followers']} | {row['per_process']} | {row['processes']} | {row['grouping']} |"
          f" {100 * row['messages_between_hosts']:.0f}% | {100 * row['on_time_fraction']:.2f}% |"
          f" {100 * row['worst_agent_on_time']:.2f}% | {row['achieved_ratio']:.3f} |"
          f" {_ms(row['message_age_s']['p50'])} / {_ms(row['message_age_s']['p95'])} | {row['cpu_rate']:.2f} |"
          f" {1e3 * row['cpu_per_agent_per_sim_s']:.1f} | {row['cpu_us_per_tick']:.0f} | {row['cpu_s_total']:.1f} |"
          f" {row['load_before']:.1f} / {row['load_after']:.1f} |", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--baseline", default="25", help="follower counts for one process per agent ('' to skip)")
    p.add_argument("--hosts", action="append", default=[], help="K:N1,N2,... (K = 0: auto)")
    p.add_argument("--grouping", default="graph", choices=["graph", "order", "both"],
                   help="graph (the launcher's: neighbours together), order (the scenario's order), or both "
                        "(alternated per N)")
    p.add_argument("--repeat", type=int, default=1,
                   help="runs of each N (and grouping), one after the other; the largest N is judged by their median")
    p.add_argument("--json")
    args = p.parse_args()
    if args.repeat < 1:
        p.error(f"--repeat must be >= 1, got {args.repeat}")
    groupings = ["graph", "order"] if args.grouping == "both" else [args.grouping]
    plans = [(1, args.baseline)] + [tuple(h.split(":", 1)) for h in args.hosts]
    results: dict[str, Any] = {"rows": [], "largest_n_98pct": {}}
    print("| followers N | agents / process K | processes | grouping | messages between hosts | on time | worst agent |"
          " achieved / nominal |"
          " message age p50 / p95 ms | CPU cores used | CPU ms per agent per sim s | CPU µs per tick | CPU s in all |"
          " load 1 min before / after |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp_name:
        for k_text, counts in plans:
            k: int | str = "auto" if str(k_text) == "0" else int(k_text)
            best = 0
            for n in (int(v) for v in counts.split(",") if v):
                for grouping in groupings:
                    shares = []
                    for r in range(args.repeat):
                        row = one(Path(tmp_name), n, k, args.duration, grouping, r)
                        results["rows"].append(row)
                        _print(row)
                        shares.append(row["on_time_fraction"])
                    if statistics.median(shares) >= 0.98 and grouping == groupings[0]:
                        best = max(best, n)
            results["largest_n_98pct"][str(k)] = best
            print(f"K = {k}: largest N with >= 98% of ticks on time"
                  f"{f' (median of {args.repeat} runs)' if args.repeat > 1 else ''}: {best} followers", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
