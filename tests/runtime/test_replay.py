"""Record and replay: a run re-executed from its agents' recorded inputs equals itself, and a record that is not the
run's is caught (a dropped message, a moved tick, no inputs at all)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import msgpack
import pytest

from lftrack import scenarios
from lftrack.agents.runtime.replay import replay_run
from lftrack.agents.runtime.telemetry import read_records
from lftrack.agents.runtime.virtual import run_virtual_to_dir
from lftrack.agents.testing.soundness import run_problems, tick_accounting
from lftrack.scenarios import Scenario
from lftrack.transport.faults import Bernoulli, Constant, Crash, FaultModel, LinkFaults

FAULTS = FaultModel(default=LinkFaults(delay=Constant(0.02), jitter=0.005, loss=Bernoulli(0.2), duplicate=0.05),
                    crashes=(Crash("f3", at=4.0, restart=6.0, resume=False), Crash("f4", at=5.0, restart=7.0,
                                                                                    resume=True)))


@pytest.fixture(scope="module")
def paper() -> Scenario:
    sc = scenarios.load("paper-first-order")
    return dataclasses.replace(sc, runtime=dataclasses.replace(sc.runtime, rate_hz=100.0, rates={}))


@pytest.fixture(scope="module")
def recorded(paper: Scenario, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("replay") / "run"
    run_virtual_to_dir(paper, out, duration=10.0, faults=FAULTS, seed=5, record_inputs=True, progress=False)
    return out


def _rewrite(src: Path, dst: Path, agent: str, edit: Callable[[list[dict]], list[dict]]) -> None:
    """Copy the run directory ``src`` to ``dst`` with ``agent``'s records passed through ``edit``."""
    subprocess.run(["cp", "-r", str(src), str(dst)], check=True)
    path = dst / "agents" / f"{agent}.telemetry"
    records = edit(read_records(path))
    path.write_bytes(b"".join(msgpack.packb(r, use_bin_type=True) for r in records))


def test_a_faulty_virtual_run_with_restarts_equals_its_replay(recorded: Path) -> None:
    result = replay_run(recorded)
    assert result.exact, result.to_json()
    assert result.max_diff == 0.0  # a core is deterministic: to the bit, not to round-off
    f1, f3 = result.agents["f1"], result.agents["f3"]
    assert f1.messages > 1000 and f1.replayed == f1.ticks == 1001
    assert f3.ticks < 1001  # down from 4 to 6 s: its restart is one of the inputs the replay fed in
    assert any(r["k"] == "restart" for r in read_records(recorded / "agents" / "f4.telemetry"))
    assert run_problems(recorded, min_delivery=0.5) == []


def test_a_dropped_message_is_found_at_the_tick_that_used_it(recorded: Path, tmp_path: Path) -> None:
    dropped: list[float] = []

    def drop_one(records: list[dict]) -> list[dict]:  # one message a tick used (not a duplicate, not overwritten)
        payloads = [r["p"] for r in records if r["k"] == "rx"]
        rx = [k for k, r in enumerate(records) if r["k"] == "rx" and r["t"] > 2.0 and records[k + 1]["k"] == "tick"
              and payloads.count(r["p"]) == 1]
        dropped.append(records[rx[0]]["t"])
        return records[:rx[0]] + records[rx[0] + 1:]

    _rewrite(recorded, tmp_path / "run", "f2", drop_one)
    result = replay_run(tmp_path / "run")
    assert not result.exact and result.agents["f1"].exact
    f2 = result.agents["f2"]
    assert f2.max_diff > 1e-9 and f2.first_diff_t is not None and f2.first_diff_t >= dropped[0]


def test_a_moved_tick_differs(recorded: Path, tmp_path: Path) -> None:
    def move(records: list[dict]) -> list[dict]:
        ticks = [r for r in records if r["k"] == "tick"]
        ticks[300]["t"] += 0.004
        return records

    _rewrite(recorded, tmp_path / "run", "f5", move)
    assert replay_run(tmp_path / "run").agents["f5"].first_diff_t == pytest.approx(3.004)


def test_a_run_without_recorded_inputs_is_not_called_exact(paper: Scenario, tmp_path: Path) -> None:
    run_virtual_to_dir(paper, tmp_path / "run", duration=2.0, progress=False)
    result = replay_run(tmp_path / "run")
    assert not result.exact
    assert not result.agents["f1"].inputs_recorded and result.agents["leader"].inputs_recorded  # nobody sends to it


def test_tick_accounting_finds_a_tick_that_vanished(recorded: Path, tmp_path: Path) -> None:
    [(ticked, missed, first, last)] = tick_accounting(read_records(recorded / "agents" / "f1.telemetry"), 100.0)
    assert (ticked, missed, first, last) == (1001, 0, 0, 1000)

    def lose_ticks(records: list[dict]) -> list[dict]:
        ticks = [k for k, r in enumerate(records) if r["k"] == "tick"]
        return [r for k, r in enumerate(records) if k not in ticks[500:503]]

    _rewrite(recorded, tmp_path / "run", "f1", lose_ticks)
    problems = run_problems(tmp_path / "run", min_delivery=0.5, replay=False)
    assert problems == ["f1: 1001 tick slots from 0 to 1000, but only 998 ticked and 0 counted missed"]


def test_the_replay_command_says_so_with_its_exit_code(recorded: Path, tmp_path: Path) -> None:
    def cli(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "lftrack", "replay", *args], capture_output=True, text=True,
                              timeout=120, stdin=subprocess.DEVNULL)

    ok = cli(str(recorded), "--agents", "leader,f1", "--json", str(tmp_path / "replay.json"))
    assert ok.returncode == 0 and "equals its replay" in ok.stdout, ok.stdout + ok.stderr
    assert (tmp_path / "replay.json").read_text().count('"exact": true') == 3
    missing = cli(str(tmp_path / "nowhere"))
    assert missing.returncode == 2 and "no agents/ folder" in missing.stderr and "Traceback" not in missing.stderr
    _rewrite(recorded, tmp_path / "bad", "f2", lambda rs: [r for r in rs if r["k"] != "rx" or r["t"] < 3.0])
    bad = cli(str(tmp_path / "bad"))
    assert bad.returncode == 1 and "DIFFERS" in bad.stdout


def test_a_killed_life_counts_the_inputs_it_recorded(recorded: Path, tmp_path: Path) -> None:
    """f1's stats record gone (a kill before the end): what it kept from its neighbours is counted from its rx
    records; without those either, nothing arrived on its links as far as the records tell."""
    _rewrite(recorded, tmp_path / "killed", "f1", lambda records: [r for r in records if r["k"] != "stats"])
    assert run_problems(tmp_path / "killed", min_delivery=0.5, replay=False) == []
    _rewrite(recorded, tmp_path / "deaf", "f1", lambda records: [r for r in records if r["k"] not in ("stats", "rx")])
    problems = run_problems(tmp_path / "deaf", replay=False)
    assert sorted(problems) == [f"{src}->f1: f1 kept 0 of 1001 messages (< 0.25)" for src in ("f2", "f5", "leader")]
