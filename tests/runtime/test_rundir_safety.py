"""A run directory is owned, locked, never silently reused, and always says how its run ended.

The lock and the refusals, the ``abandoned`` state of a ``running`` status whose owner died, a full disk and a
read-only folder (tmpfs, root only), SIGTERM of ``simulate``, of a virtual run and of a sweep, the report of an
agent that died. Waits poll conditions (``crash_testkit.wait_for``); nothing is timed.
"""

from __future__ import annotations

import io
import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from crash_testkit import LONG, tmpfs, wait_for

from lftrack import scenarios
from lftrack.agents.cli import main
from lftrack.agents.progress import Progress
from lftrack.agents.rundir import RunDir, RunDirInUse, read_status
from lftrack.agents.runlock import RunDirError, owner_alive, owner_record
from lftrack.agents.runtime import collect
from lftrack.agents.runtime.deaths import exit_reason, mark_deaths
from lftrack.agents.runtime.results import write_distributed_run
from lftrack.agents.runtime.telemetry import TelemetryWriter, read_records
from lftrack.agents.runtime.virtual import simulate_virtual

SCENARIO = "paper-first-order"


def _state(path: Path) -> str:
    return json.loads((path / "status.json").read_text())["state"]


def test_a_held_run_directory_refuses_a_second_owner_and_is_free_again_after(tmp_path: Path,
                                                                            capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    with RunDir(out, "run"):
        with pytest.raises(RunDirInUse, match=f"in use by another lftrack process \\(pid {os.getpid()}"):
            RunDir(out, "run")
        assert main(["simulate", SCENARIO, "--out", str(out), "--duration", "1"]) == 2
        assert f"{out} is in use by another lftrack process" in capsys.readouterr().err
        assert _state(out) == "running"
    assert _state(out) == "complete"
    with RunDir(out, "run"):  # released at the end
        pass


def test_the_lock_is_not_inherited_by_child_processes(tmp_path: Path) -> None:
    out = tmp_path / "run"
    with RunDir(out, "run"):
        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        with RunDir(out, "run"):  # an orphan agent must never keep the folder locked
            pass
    finally:
        child.kill()
        child.wait()


@pytest.mark.slow
def test_simulate_refuses_another_kind_of_run_unless_forced(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "real"
    with RunDir(out, "run") as rundir:
        rundir.write_json("metrics.json", {"from": "the real run"})
    assert main(["simulate", SCENARIO, "--out", str(out), "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert "holds an earlier lftrack run run" in err and "--force" in err and "Traceback" not in err
    assert json.loads((out / "metrics.json").read_text()) == {"from": "the real run"}
    assert main(["simulate", SCENARIO, "--out", str(out), "--duration", "1"]) == 2  # still refused
    assert main(["simulate", SCENARIO, "--out", str(out), "--duration", "1", "--force"]) == 0
    assert json.loads((out / "status.json").read_text())["kind"] == "simulate"
    assert main(["simulate", SCENARIO, "--out", str(out), "--duration", "1"]) == 0  # its own kind: replaced


def test_an_out_that_is_a_file_is_refused_with_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    file = tmp_path / "file"
    file.write_text("mine")
    with pytest.raises(SystemExit) as exited:  # refused by the flag's own check, before any run directory
        main(["simulate", SCENARIO, "--out", str(file), "--duration", "1"])
    assert exited.value.code == 2
    assert f"{file}' is an existing file, not a folder" in capsys.readouterr().err
    assert file.read_text() == "mine"
    with pytest.raises(RunDirError, match="is a file"):  # and by the run directory itself, from Python
        RunDir(file, "simulate")


def test_a_running_status_whose_owner_was_killed_reads_abandoned(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    code = (f"import os, signal; from lftrack.agents.rundir import RunDir; r = RunDir({str(out)!r}, 'run'); "
            "os.kill(os.getpid(), signal.SIGKILL)")
    owner = subprocess.run([sys.executable, "-c", code], timeout=LONG)
    assert owner.returncode == -signal.SIGKILL
    assert _state(out) == "running"
    status = read_status(out)
    assert status is not None and status["state"] == "abandoned" and "is gone" in status["detail"]
    assert _state(out) == "abandoned"  # recorded
    assert main(["status", str(out)]) == 1
    assert capsys.readouterr().out.startswith("abandoned (lftrack run")
    with RunDir(out, "run"):  # a folder left by a dead owner is free
        assert (read_status(out) or {})["state"] == "running"
        assert main(["status", str(out)]) == 3  # alive: this process


def test_owner_liveness_checks_pid_start_time_and_host() -> None:
    me = owner_record()
    assert owner_alive(me) is True
    if me["start_ticks"] is not None:  # a reused pid has another start time
        assert owner_alive({**me, "start_ticks": me["start_ticks"] + 1}) is False
    assert owner_alive({**me, "host": socket.gethostname() + "-elsewhere"}) is None
    assert owner_alive(None) is None and owner_alive({"pid": "1"}) is None


def test_the_progress_bar_does_not_jump_to_100_percent_when_interrupted() -> None:
    stream = io.StringIO()
    with pytest.raises(KeyboardInterrupt), Progress(10.0, "work", stream=stream, enabled=True) as bar:
        bar.update(3.0)
        raise KeyboardInterrupt
    assert "30.0%" in stream.getvalue() and "100.0%" not in stream.getvalue()
    stream = io.StringIO()
    with Progress(10.0, "work", stream=stream, enabled=True) as bar:
        bar.update(3.0)
    assert "100.0%" in stream.getvalue()


@pytest.mark.slow
def test_a_dead_agent_is_named_in_the_report_and_its_gap_is_not_missing_data(tmp_path: Path) -> None:
    scenario = scenarios.load(SCENARIO)
    result = simulate_virtual(scenario, duration=6.0, progress=False)
    records = dict(result.records)
    records["f3"] = [r for r in records["f3"] if r.get("k") != "stats" and r["t"] <= 2.5]  # killed at 2.5 s
    codes = {a: 0 for a in records} | {"f3": -signal.SIGKILL}
    deaths = mark_deaths(records, codes, duration=6.0)
    assert [(d["agent"], d["t"], d["signal"]) for d in deaths] == [("f3", records["f3"][-2]["t"], "SIGKILL")]
    with RunDir(tmp_path / "run", "virtual") as rundir:
        metrics = write_distributed_run(rundir, scenario, records, kind="virtual", duration=6.0,
                                        extra={"deaths": deaths})
    report = (tmp_path / "run" / "report.md").read_text()
    assert report.index("## Processes that died") < report.index("## Health")
    assert f"**f3** killed by SIGKILL at t = {deaths[0]['t']:.3f} s" in report
    assert "missing_data" not in {w["code"] for w in metrics["health"]["warnings"]}
    assert exit_reason(-signal.SIGTERM) == "killed by SIGTERM" and exit_reason(5).startswith("could not write")


def _started(log: Path, label: str) -> bool:
    return log.exists() and label in log.read_text(errors="replace")


@pytest.mark.slow
@pytest.mark.parametrize(("args", "label", "kind"), [
    (["simulate", SCENARIO, "--duration", "600"], "ideal [", "simulate"),
    (["run", SCENARIO, "--virtual", "--duration", "600"], f"virtual {SCENARIO} [", "virtual"),
    (["sweep", SCENARIO, "--delay", "0", "--loss", "0", "--duration", "600"], "ideal (same tick) [", "sweep"),
])
def test_sigterm_leaves_interrupted_and_no_full_progress_bar(tmp_path: Path, args: list[str], label: str,
                                                             kind: str) -> None:
    out, log = tmp_path / "out", tmp_path / "output.txt"
    with open(log, "w") as sink:
        proc = subprocess.Popen([sys.executable, "-m", "lftrack", *args, "--out", str(out)], stdout=sink,
                                stderr=subprocess.STDOUT, env={**os.environ, "LFTRACK_PROGRESS": "1"})
        try:
            wait_for(lambda: _started(log, label), f"the progress bar of {label!r}")
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=LONG)
        finally:
            if proc.poll() is None:
                proc.kill()
    output = log.read_text(errors="replace")
    assert proc.returncode == 130, output
    status = json.loads((out / "status.json").read_text())
    assert (status["state"], status["kind"]) == ("interrupted", kind), status
    assert "100.0%" not in output and "Traceback" not in output


@pytest.mark.slow
def test_two_runs_into_one_folder_one_is_refused_and_nothing_is_mixed(tmp_path: Path) -> None:
    out = tmp_path / "shared"
    args = [sys.executable, "-m", "lftrack", "run", SCENARIO, "--virtual", "--duration", "20", "--out", str(out)]
    procs = [subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for _ in range(2)]
    outputs = [p.communicate(timeout=LONG)[0] for p in procs]
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 2], outputs
    refused = outputs[[p.returncode for p in procs].index(2)]
    assert ("in use by another lftrack process" in refused or "already holds the telemetry" in refused), refused
    assert _state(out) == "complete"
    telemetry = sorted((out / "agents").glob("*.telemetry"))
    assert len(telemetry) == 6
    for path in telemetry:  # one run's records: one closing stats record per agent
        assert sum(r.get("k") == "stats" for r in read_records(path)) == 1, path


@pytest.mark.slow
def test_a_full_disk_fails_simulate_with_exit_1_and_the_reason(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    with tmpfs(tmp_path / "small", "200k") as small:
        assert main(["simulate", SCENARIO, "--out", str(small / "sim"), "--duration", "20"]) == 1
        err = capsys.readouterr().err
        assert "No space left on device" in err and f"run directory {small / 'sim'}" in err
        status = json.loads((small / "sim" / "status.json").read_text())
        assert status["state"] == "failed" and "No space left on device" in status["detail"]


@pytest.mark.parametrize("args", [["simulate", SCENARIO, "--duration", "1"],
                                  ["run", SCENARIO, "--virtual", "--duration", "1"]])
def test_a_read_only_folder_is_refused_with_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                   args: list[str]) -> None:
    with tmpfs(tmp_path / "ro", "1m", read_only=True) as ro:
        for out in (ro / "existing", ro / "new"):
            with pytest.raises(SystemExit) as exited:  # the flag's own check, before any run directory
                main([*args, "--out", str(out)])
            assert exited.value.code == 2 and "is not writable" in capsys.readouterr().err
            with pytest.raises(RunDirError, match=f"cannot use {out} as the run directory: Read-only file system"):
                RunDir(out, args[0])  # and the run directory itself, from Python
        assert sorted(p.name for p in ro.iterdir()) == ["existing"] and not any((ro / "existing").iterdir())


@pytest.mark.slow
def test_collect_marks_an_agent_without_a_clean_end_and_says_degraded(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """Telemetry of a virtual run on a shared volume, f2's cut at t = 3 s without its closing stats record."""
    scenario, t0, folder = scenarios.load(SCENARIO), 1000.0, tmp_path / "telemetry"
    result = simulate_virtual(scenario, duration=6.0, progress=False)
    for agent, records in result.records.items():
        if agent == "f2":
            records = [r for r in records if r.get("k") != "stats" and r["t"] <= 3.0]
        with TelemetryWriter(folder / f"{agent}.telemetry") as writer:
            writer.write({"k": "event", "t": 0.0, "what": "start", "agent": agent, "t0": t0, "duration": 6.0,
                          "speed": 1.0})
            for record in records:
                if record.get("what") != "start":
                    writer.write(record)

    async def no_zenoh(*args: Any, **kwargs: Any) -> dict[str, Any]:
        return {"presence_s": 0.0, "t0": t0, "start_resent": [], "not_stopped": [],
                "events": [{"t": 3.2, "agent": "f2", "what": "lost"}]}

    monkeypatch.setattr(collect, "_coordinate", no_zenoh)
    opts = collect.CollectOptions(run="cut", telemetry=folder, out=tmp_path / "run", duration=6.0)
    metrics, _ = collect.collect_to_dir(scenario, opts, zenoh_options=None)
    (death,) = metrics["deaths"]
    assert (death["agent"], death["exit_code"], death["seen_lost_t"]) == ("f2", None, 3.2) and death["t"] <= 3.0
    status = json.loads((tmp_path / "run" / "status.json").read_text())
    assert status["state"] == "degraded" and "f2 ended without its closing record" in status["detail"]
    assert "**f2** ended without its closing record" in (tmp_path / "run" / "report.md").read_text()


def test_only_agents_that_died_before_their_end_are_marked() -> None:
    """Exit 0, or signalled by the launcher after its closing stats record (hung on the way out): not a death."""
    tick, stats = {"k": "tick", "t": 1.0, "v": {}}, {"k": "stats", "t": 9.0}
    records = {"leader": [tick, stats], "f1": [tick, stats], "f2": [tick], "f3": [tick, {**tick, "t": 2.0}]}
    codes = {"leader": 0, "f1": -signal.SIGTERM, "f2": -signal.SIGTERM, "f3": 1, "f4": -signal.SIGKILL}
    deaths = mark_deaths(records, codes, duration=9.0, stopped_after_end=["f1", "f2"])
    assert [(d["agent"], d["t"], d["reason"]) for d in deaths] == [
        ("f2", 1.0, "killed by SIGTERM"), ("f3", 2.0, "crashed (an error, see its log)"),
        ("f4", 0.0, "killed by SIGKILL")]
    assert records["f3"][-1]["what"] == "died" and records["f1"] == [tick, stats] and records["f4"][0]["ticks"] == 0
