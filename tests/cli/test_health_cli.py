"""Health warnings end to end: a long coarse-tick run whose d_i runs away warns; a fine-tick run does not."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from lftrack import scenarios

pytestmark = pytest.mark.timeout(240)


def simulate(tmp_path: Path, name: str, *args: str) -> tuple[subprocess.CompletedProcess[str], Path]:
    """The paper's first-order scenario, the sgn terms as printed (explicit; implicit would settle d_i)."""
    out = tmp_path / name
    shipped = scenarios.resolve("paper-first-order").read_text()
    scenario = tmp_path / "explicit.toml"
    scenario.write_text(shipped.replace('discretization = "implicit"', 'discretization = "explicit"'))
    assert 'discretization = "explicit"' in scenario.read_text()
    res = subprocess.run([sys.executable, "-m", "lftrack", "simulate", str(scenario), "--out", str(out), *args],
                         capture_output=True, text=True, timeout=200, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    return res, out


def test_a_long_coarse_tick_run_warns_that_d_grows_without_bound(tmp_path: Path) -> None:
    """Euler at 10 ms for 120 s: d_i of f1 rises ~0.09 /s over the last 20 s and speeds up (measured 0.081, then
    0.101 /s); the rule is >= 0.005 /s and not slowing down."""
    res, out = simulate(tmp_path, "coarse", "--method", "euler", "--dt", "0.01", "--duration", "120")
    health = json.loads((out / "metrics.json").read_text())["health"]
    assert [w["code"] for w in health["warnings"]] == ["d_unbounded"]
    assert health["d_growth"]["max_rate"] > 0.05
    status = json.loads((out / "status.json").read_text())
    assert status["state"] == "complete" and status["warnings"] == [health["warnings"][0]["message"]]
    assert "warning (d_unbounded)" in res.stdout
    report = (out / "report.md").read_text()
    assert report.index("## Health") < report.index("## Run") and "**1 warning**" in report


def test_a_fine_tick_run_is_quiet_and_beats_the_baseline(tmp_path: Path) -> None:
    """Euler at 2 ms for 60 s: d_i rises < 0.002 /s at the end; the steady error is a few percent of the
    no-observer baseline's (consensus-first-order at the same tick)."""
    res, out = simulate(tmp_path, "fine", "--method", "euler", "--dt", "0.002", "--duration", "60")
    health = json.loads((out / "metrics.json").read_text())["health"]
    assert health["warnings"] == [] and health["status"] == "ok"
    assert health["d_growth"]["max_rate"] < 0.005
    assert health["baseline"]["algorithm"] == "consensus-first-order" and health["baseline"]["ratio"] < 0.2
    assert json.loads((out / "status.json").read_text())["warnings"] == []
    assert "health: OK" in res.stdout and "**OK**: no warnings." in (out / "report.md").read_text()
