"""Virtual time agrees with real Zenoh processes, with and without the scenario's [network] faults.

Both runs use the same agent cores, codec and fault model (``FaultyTransport`` wraps the Zenoh transport
in a real run and the memory bus in a virtual one), at 100 Hz. What differs is only what the machine
does: real ticks wake a little late and jitter, real delivery takes ~0.1-0.2 ms instead of exactly one
tick. Measured here (30 s, speed 2): fault-free max |x_real - x_virtual| 0.067, RMS 0.031; with 50 ms
delay and 20% loss max 0.029, RMS 0.013. Bounds: 3x those.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.analysis.timeseries_io import load_npz
from lftrack.agents.runtime.launch import run_to_dir
from lftrack.agents.runtime.virtual import run_virtual_to_dir

pytestmark = [pytest.mark.integration]

FAULTS = '\n[network]\nseed = 3\n[network.default]\ndelay = {kind = "constant", value = 0.05}\n' \
         'loss = {kind = "bernoulli", p = 0.2}\n'


def _scenario(tmp_path: Path, faults: str) -> scenarios.Scenario:
    text = Path(scenarios.shipped()["paper-first-order"]).read_text().replace("rate_hz = 200.0", "rate_hz = 100.0")
    assert "rate_hz = 100.0" in text
    path = tmp_path / "paper-100hz.toml"
    path.write_text(text + faults)
    return scenarios.load(path)


@pytest.mark.parametrize(("faults", "max_gap", "rms_gap"), [("", 0.2, 0.1), (FAULTS, 0.1, 0.05)],
                         ids=["fault-free", "delay-and-loss"])
def test_virtual_run_matches_real_zenoh_run(tmp_path: Path, faults: str, max_gap: float, rms_gap: float) -> None:
    scenario = _scenario(tmp_path, faults)
    real = run_to_dir(scenario, tmp_path / "real", speed=2.0, duration=30.0)
    virtual = run_virtual_to_dir(scenario, tmp_path / "virtual", duration=30.0)
    r, _ = load_npz(tmp_path / "real" / "timeseries.npz")
    v, _ = load_npz(tmp_path / "virtual" / "timeseries.npz")
    gap = np.abs(r["x"] - v["x"])
    assert np.nanmax(gap) < max_gap and np.sqrt(np.nanmean(gap**2)) < rms_gap
    for m in (real, virtual):
        age = m["network"]["message_age_s"]["p50"]
        assert age == pytest.approx(0.06 if faults else 0.01, abs=0.006)  # delay + up to one 10 ms tick
    if faults:  # the configured loss is what the real links lost (binomial bound, 4.5 sigma)
        for link, counts in real["network"]["links"].items():
            n, lost = counts["sent"], counts["lost"]
            assert abs(lost / n - 0.2) < 4.5 * np.sqrt(0.2 * 0.8 / n), link
