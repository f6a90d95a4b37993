"""Long virtual-time runs: does the adaptive gain d_i stay bounded, and does tracking hold, over 600 s?

For each scenario, tick rate and ``[runtime] discretization`` (explicit = the sgn terms as printed,
implicit = the proximal step of lftrack.agents.core.discrete), one fault-free virtual run
(``simulate_virtual``, seed 0) and, from its merged time series:

- ``max d_i`` over the followers at 60, 300 and 600 s;
- the tail error at 60 and 600 s: max over followers of ``|x_i - x0|`` over the last 20 s before it.

    python bench/long_runs.py [--scenarios paper-first-order paper-second-order] [--rates 100 200]
                              [--discretizations explicit implicit] [--duration 600] [--json OUT]

Runs one at a time (a 600 s run at 200 Hz takes a few minutes of one core).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere without installing lftrack
    sys.path.insert(0, str(ROOT))

from lftrack import scenarios  # noqa: E402
from lftrack.agents.runtime.results import merge_run  # noqa: E402
from lftrack.agents.runtime.virtual import simulate_virtual  # noqa: E402
from lftrack.transport.faults import FaultModel  # noqa: E402

D_AT = (60.0, 300.0, 600.0)
TAIL_AT = (60.0, 600.0)
TAIL = 20.0


def measure(name: str, rate: float, discretization: str, duration: float) -> dict[str, Any]:
    sc = scenarios.load(name)
    sc = dataclasses.replace(sc, runtime=dataclasses.replace(sc.runtime, rate_hz=rate, discretization=discretization))
    started = time.process_time()
    run = simulate_virtual(sc, duration=duration, faults=FaultModel.none(), progress=False)
    cpu = time.process_time() - started
    ts = merge_run(sc, run.records, duration)
    t = ts["t"]
    err = np.linalg.norm(ts["x"] - ts["x0"][:, None, :], axis=-1)  # (T, N)
    d = ts["d"].max(axis=-1)  # (T, N), worst component
    out: dict[str, Any] = {"scenario": name, "rate_hz": rate, "discretization": discretization,
                           "duration": duration, "cpu_s": cpu}
    for at in (a for a in D_AT if a <= duration + 1e-9):
        out[f"d_max@{at:g}"] = float(np.nanmax(d[np.argmin(np.abs(t - at))]))
    for at in (a for a in TAIL_AT if a <= duration + 1e-9):
        window = (t >= at - TAIL) & (t <= at + 1e-9)
        out[f"tail@{at:g}"] = float(np.nanmax(err[window]))
    late = sum(r.get("late_steps", 0) for recs in run.records.values() for r in recs if r.get("k") == "stats")
    out["late_steps"] = late
    return out


def table(rows: list[dict[str, Any]]) -> str:
    keys = [k for k in rows[0] if k.startswith(("d_max@", "tail@"))]
    head = ["scenario", "Hz", "discretization", *keys, "d(600)/d(60)", "cpu s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        ratio = r.get("d_max@600", np.nan) / r["d_max@60"] if r.get("d_max@60") else float("nan")
        cells = [r["scenario"], f"{r['rate_hz']:g}", r["discretization"], *(f"{r[k]:.3g}" for k in keys),
                 f"{ratio:.3g}", f"{r['cpu_s']:.0f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenarios", nargs="+", default=["paper-first-order", "paper-second-order"])
    p.add_argument("--rates", nargs="+", type=float, default=[100.0, 200.0])
    p.add_argument("--discretizations", nargs="+", default=["explicit", "implicit"],
                   choices=["explicit", "implicit"])
    p.add_argument("--duration", type=float, default=600.0)
    p.add_argument("--json", type=Path, help="also write the rows as JSON here")
    args = p.parse_args()
    rows = []
    for name in args.scenarios:
        for rate in args.rates:
            for disc in args.discretizations:
                rows.append(measure(name, rate, disc, args.duration))
                print(json.dumps(rows[-1]), flush=True)
    print(table(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
