"""``lftrack run --virtual --engine batch`` and the sweep's new axes, engines and intervals, through the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.cli import main
from lftrack.scenarios import scenario_spec

pytestmark = pytest.mark.timeout(300)


def test_run_on_the_batched_engine_gives_the_agent_runners_metrics(tmp_path: Path) -> None:
    args = ["run", "paper-first-order", "--virtual", "--duration", "6"]
    assert main([*args, "--engine", "batch", "--out", str(tmp_path / "batch")]) == 0
    assert main([*args, "--out", str(tmp_path / "agents")]) == 0
    batch = json.loads((tmp_path / "batch" / "metrics.json").read_text())
    agents = json.loads((tmp_path / "agents" / "metrics.json").read_text())
    assert batch["virtual"]["engine"] == "batch" and "engine" not in agents["virtual"]
    for path in (("tracking", "tail_max"), ("deviation_from_ideal", "x", "rms")):
        a, b = agents, batch
        for key in path:
            a, b = a[key], b[key]
        assert b == pytest.approx(a, abs=1e-9)
    npz_a, npz_b = np.load(tmp_path / "agents" / "timeseries.npz"), np.load(tmp_path / "batch" / "timeseries.npz")
    np.testing.assert_allclose(npz_b["x"], npz_a["x"], rtol=0, atol=1e-9)
    assert (tmp_path / "batch" / "report.md").is_file() and not (tmp_path / "batch" / "agents").exists()


def test_engine_batch_needs_virtual(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "paper-first-order", "--engine", "batch", "--out", str(tmp_path)]) == 2
    assert "--virtual" in capsys.readouterr().err


def test_what_cannot_be_batched_falls_back_and_says_why(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = scenario_spec(scenarios.load("paper-first-order"))
    spec["runtime"]["jitter"] = 0.2
    path = tmp_path / "jittery.json"
    path.write_text(json.dumps(spec))
    assert main(["run", str(path), "--virtual", "--engine", "batch", "--duration", "2",
                 "--out", str(tmp_path / "run")]) == 0
    assert "tick jitter" in capsys.readouterr().err
    assert (tmp_path / "run" / "agents").is_dir()  # the agent runner's telemetry: it really fell back


def test_a_parameter_sweep_reports_intervals_side_by_side(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    assert main(["sweep", "simplified-first-order", "--delay", "0.02", "--loss", "0,0.4", "--seeds", "3",
                 "--duration", "4", "--param", "params.c=0.5,1", "--jobs", "2", "--out", str(out)]) == 0
    summary = json.loads((out / "sweep.json").read_text())
    assert summary["variants"] == ["c=0.5", "c=1"] and set(summary["engines"].values()) == {"batch"}
    cells = {(c["variant"], c["loss"]): c for c in summary["cells"]}
    lossy = cells[("c=1", 0.4)]
    assert lossy["seeds"] == 3 and lossy["tail_error_lo"] < lossy["tail_error"] < lossy["tail_error_hi"]
    clean = cells[("c=1", 0.0)]  # nothing random: every seed the same run, a zero-width interval
    assert clean["tail_error_lo"] == pytest.approx(clean["tail_error_hi"])
    assert cells[("c=0.5", 0.0)]["tail_error"] != clean["tail_error"]  # c changed the runs
    assert len(summary["runs"]) == 12 and {r["engine"] for r in summary["runs"]} == {"batch"}
    report = (out / "report.md").read_text()
    assert "## Variants side by side" in report and "| delay [s] | loss | c=0.5 | c=1 |" in report
    assert f"{lossy['tail_error']:.3g} [{lossy['tail_error_lo']:.3g}, {lossy['tail_error_hi']:.3g}]" in report
    assert (out / "heatmap_tail_error.png").stat().st_size > 5000


def test_bad_sweep_axes_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = ["sweep", "paper-first-order", "--delay", "0", "--loss", "0", "--out", str(tmp_path)]
    with pytest.raises(SystemExit) as exc:
        main([*base, "--param", "params.c"])
    assert exc.value.code == 2 and "KEY=V1,V2" in capsys.readouterr().err
    assert main([*base, "--param", "params.zz=1"]) == 2
    assert "params.zz: unknown key" in capsys.readouterr().err
    assert main([*base, "--algorithm", "leader-relay", "--engine", "batch"]) == 2
    assert "cannot run on the batched engine" in capsys.readouterr().err


def test_the_sweep_falls_back_to_the_agent_runner_for_an_algorithm_it_cannot_batch(tmp_path: Path) -> None:
    out = tmp_path / "relay"
    assert main(["sweep", "paper-first-order", "--delay", "0", "--loss", "0", "--duration", "2",
                 "--algorithm", "first-order,leader-relay", "--out", str(out)]) == 0
    summary = json.loads((out / "sweep.json").read_text())
    assert summary["engines"]["algorithm=first-order"] == "batch"
    assert summary["engines"]["algorithm=leader-relay"].startswith("agents (algorithm leader-relay uses per-sender")


def test_the_compile_notice_is_only_for_sweeps_that_run_batched() -> None:
    import dataclasses

    from lftrack.agents.cli import _sweeps_batched
    from lftrack.agents.sweep_axes import variants

    sc = scenarios.load("paper-first-order")
    jittery = dataclasses.replace(sc, runtime=dataclasses.replace(sc.runtime, jitter=0.1))  # falls back
    assert _sweeps_batched(sc, [], "auto") and _sweeps_batched(sc, [], "batch")
    assert not _sweeps_batched(sc, [], "agents")
    assert not _sweeps_batched(jittery, [], "auto")
    assert not _sweeps_batched(jittery, [], "batch")  # refused: the sweep says why
    assert _sweeps_batched(jittery, variants(jittery, params=[("runtime.jitter", [0.1, 0.0])]), "auto")
