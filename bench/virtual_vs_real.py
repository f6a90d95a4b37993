"""How far a real Zenoh run is from the virtual run of the same scenario, and why: the model gap, not a test.

The paper's first-order scenario at 100 Hz, 30 s at speed 2, fault-free and with 50 ms delay + 20% loss; for each,
one real run (``run_to_dir``) and one virtual run (``run_virtual_to_dir``) of the same seed, then max and RMS of
``|x_real - x_virtual|`` on the record grid, the real run's replay check, and the load average while it ran.
A real run is exact against its own replay at any load; its distance from the virtual run grows with load
(late senders push arrivals past the receiver's tick: a 50 ms delay is then used after 6 ticks, not 5).

    python bench/virtual_vs_real.py [--duration 30] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere without installing lftrack
    sys.path.insert(0, str(ROOT))

from lftrack import scenarios  # noqa: E402
from lftrack.agents.analysis.timeseries_io import load_npz  # noqa: E402
from lftrack.agents.runtime.launch import run_to_dir  # noqa: E402
from lftrack.agents.runtime.replay import replay_run  # noqa: E402
from lftrack.agents.runtime.virtual import run_virtual_to_dir  # noqa: E402

FAULTS = ('\n[network]\nseed = 3\n[network.default]\ndelay = {kind = "constant", value = 0.05}\n'
          'loss = {kind = "bernoulli", p = 0.2}\n')


def measure(faults: str, duration: float, folder: Path) -> dict[str, float | bool]:
    text = Path(scenarios.shipped()["paper-first-order"]).read_text().replace("rate_hz = 200.0", "rate_hz = 100.0")
    (folder / "s.toml").write_text(text + faults)
    sc = scenarios.load(folder / "s.toml")
    load_before = os.getloadavg()[0]
    run_to_dir(sc, folder / "real", speed=2.0, duration=duration)
    load_after = os.getloadavg()[0]
    run_virtual_to_dir(sc, folder / "virtual", duration=duration, progress=False)
    real, _ = load_npz(folder / "real" / "timeseries.npz")
    virtual, _ = load_npz(folder / "virtual" / "timeseries.npz")
    gap = np.abs(real["x"] - virtual["x"])
    replay = replay_run(folder / "real")
    return {"gap_max": float(np.nanmax(gap)), "gap_rms": float(np.sqrt(np.nanmean(gap**2))),
            "replay_exact": replay.exact, "replay_max_diff": replay.max_diff,
            "load_1min_before": load_before, "load_1min_after": load_after}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, faults in (("fault-free", ""), ("delay-and-loss", FAULTS)):
            folder = Path(tmp) / name
            folder.mkdir()
            out[name] = measure(faults, args.duration, folder)
            print(name, json.dumps(out[name]))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
