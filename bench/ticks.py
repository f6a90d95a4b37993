"""Tick rate achieved by agent processes over Zenoh on this machine, and how many agents it holds.

1. The paper scenario (6 processes) at 100 Hz and 1 kHz per agent, speed 1: achieved rate as a ratio
   of the nominal one, missed-tick fraction, on-time fraction (tick started within half a period of
   its slot; skipped slots count as late).
2. Capacity: a ring of K followers (+ leader) at 50 Hz, K growing until fewer than 98% of all ticks
   are on time; reports the largest K that met it.

    python bench/ticks.py [--duration 10] [--capacity 10,20,30,40,60] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import tomllib
from pathlib import Path
from typing import Any

from lftrack import scenarios
from lftrack.agents.runtime.launch import run_to_dir


def _scenario(tmp: Path, name: str, *, rate: float, followers: int | None = None) -> scenarios.Scenario:
    data = tomllib.loads(Path(scenarios.shipped()["paper-first-order"]).read_text())
    data["name"] = name
    data["runtime"] = {"rate_hz": rate}
    if followers is not None:
        data["graph"] = {"builder": "ring", "followers": followers, "leader_to": [1]}
        data["initial"] = {"x": [0.0] + [float((i % 7) - 3) for i in range(followers)]}
    path = tmp / f"{name}.toml"
    path.write_text(_dump(data))
    return scenarios.load(path)


def _dump(data: dict[str, Any], prefix: str = "") -> str:
    """Minimal TOML writer for the tables used here."""
    flat = [f"{k} = {json.dumps(v)}" for k, v in data.items() if not isinstance(v, dict)]
    out = ([f"[{prefix}]"] if prefix and flat else []) + flat
    for k, v in data.items():
        if isinstance(v, dict):
            out.append(_dump(v, f"{prefix}.{k}" if prefix else k))
    return "\n".join(out) + "\n"


def measure(scenario: scenarios.Scenario, out: Path, duration: float, **launch: Any) -> dict[str, Any]:
    """Tick timing of one real run (``launch``: more keywords of :func:`run_to_dir`, e.g. ``agents_per_process``)."""
    metrics = run_to_dir(scenario, out, speed=1.0, duration=duration, **launch)
    agents = metrics["network"]["agents"]
    ticks = sum(a["ticks"] for a in agents.values())
    missed = sum(a["missed_ticks"] for a in agents.values())
    on_time = sum(a["on_time_fraction"] * (a["ticks"] + a["missed_ticks"]) for a in agents.values())
    nominal = sum(a["rate_hz"] * duration for a in agents.values())
    return {"agents": len(agents), "rate_hz": scenario.runtime.rate_hz, "achieved_ratio": ticks / nominal,
            "missed_fraction": missed / max(ticks + missed, 1), "on_time_fraction": on_time / max(ticks + missed, 1),
            "worst_agent_on_time": min(a["on_time_fraction"] for a in agents.values()),
            "message_age_s": metrics["network"]["message_age_s"],  # at use, over every agent (p50, p95, max)
            "overflowed": sum(int(a["overflowed"]) for a in agents.values())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--rates", default="100,1000", help="per-agent tick rates for the paper scenario")
    p.add_argument("--capacity", default="10,20,30,40,60", help="follower counts to try at 50 Hz ('' to skip)")
    p.add_argument("--json")
    args = p.parse_args()
    results: dict[str, Any] = {"rates": [], "capacity": []}
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        print("| agents | rate (Hz) | achieved / nominal | missed | on time | worst agent on time |")
        print("|---|---|---|---|---|---|")
        for rate in (float(v) for v in args.rates.split(",") if v):
            row = measure(_scenario(tmp, f"rate{int(rate)}", rate=rate), tmp / f"rate{int(rate)}", args.duration)
            results["rates"].append(row)
            _print(row)
        best = 0
        for k in (int(v) for v in args.capacity.split(",") if v):
            row = measure(_scenario(tmp, f"cap{k}", rate=50.0, followers=k), tmp / f"cap{k}", args.duration)
            results["capacity"].append(row)
            _print(row)
            if row["on_time_fraction"] < 0.98:
                break
            best = row["agents"]
        results["max_agents_at_50hz_98pct"] = best
        print(f"largest run with >= 98% of ticks on time at 50 Hz: {best} agent processes")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


def _print(row: dict[str, Any]) -> None:
    print(f"| {row['agents']} | {row['rate_hz']:g} | {row['achieved_ratio']:.3f} |"
          f" {100 * row['missed_fraction']:.2f}% | {100 * row['on_time_fraction']:.2f}% |"
          f" {100 * row['worst_agent_on_time']:.2f}% |", flush=True)


if __name__ == "__main__":
    main()
