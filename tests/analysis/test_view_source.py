"""The live view's data (no browser): rows from growing telemetry files, from a timeseries.npz, link health."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import lftrack
from lftrack.agents.analysis.timeseries_io import load_npz
from lftrack.agents.runtime.telemetry import TelemetryWriter, read_records, tick_record
from lftrack.agents.view.source import ViewSource, link_health, load_scenario

pytestmark = pytest.mark.timeout(240)

FAULTS = {"seed": 1, "partition": [{"start": 1.0, "end": 2.0, "links": [["leader", "f1"]]}]}


def drain(source: ViewSource) -> dict[str, dict[str, list]]:
    """Poll until nothing new comes; the rows per series, concatenated."""
    out: dict[str, dict[str, list]] = {}
    while True:
        update = source.poll()
        if not any(rows["t"] for rows in update.rows.values()):
            return out
        for name, rows in update.rows.items():
            for col, values in rows.items():
                out.setdefault(name, {}).setdefault(col, []).extend(values)


@pytest.fixture(scope="module")
def virtual_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("view") / "run"
    lftrack.run_virtual("paper-first-order", duration=3.0, faults=FAULTS, out=out)
    return out


def test_a_run_directory_gives_decimated_rows_whose_errors_match_the_telemetry(virtual_dir: Path) -> None:
    scenario = load_scenario(virtual_dir)
    assert scenario is not None
    source = ViewSource(virtual_dir, scenario, step=0.05, max_bytes=4096)  # small reads: many polls
    rows = drain(source)
    assert set(rows) == {"leader", "f1", "f2", "f3", "f4", "f5"}
    leader = {t: x for t, x in zip(rows["leader"]["t"], rows["leader"]["px"], strict=True)}
    checked = 0
    for f in ("f1", "f3"):
        t = np.array(rows[f]["t"])
        assert np.all(np.diff(t) >= 0.05 - 1e-9) and t[-1] >= 2.9
        ticks = {r["t"]: r for r in read_records(virtual_dir / "agents" / f"{f}.telemetry") if r["k"] == "tick"}
        for k in range(0, t.size, 7):
            if t[k] in leader:  # the leader ticked at the same instant: no interpolation involved
                x = ticks[t[k]]["v"]["x"][0]
                assert rows[f]["track"][k] == pytest.approx(abs(x - leader[t[k]]), abs=1e-12)
                assert rows[f]["d"][k] == pytest.approx(max(ticks[t[k]]["v"]["d"]))
                checked += 1
    assert checked > 10
    # the partition cut leader -> f1 for a second: the age of f1's leader value rose to about 1 s, then fell
    age = np.array(rows["f1"]["age_leader"])
    t = np.array(rows["f1"]["t"])
    assert age[(t > 1.9) & (t < 2.0)].max() > 0.8 and age[t > 2.2].max() < 0.1
    assert {e["what"] for e in source.live.events} >= {"start", "partition_start", "partition_end"}


def test_follower_rows_wait_for_the_leaders_telemetry(tmp_path: Path, virtual_dir: Path) -> None:
    run_dir = tmp_path / "live"
    (run_dir / "agents").mkdir(parents=True)
    (run_dir / "scenario.json").write_bytes((virtual_dir / "scenario.json").read_bytes())
    scenario = load_scenario(run_dir)
    source = ViewSource(run_dir, scenario, step=0.1)
    with TelemetryWriter(run_dir / "agents" / "f1.telemetry") as w:
        for k in range(11):
            w.write(tick_record(k * 0.1, {"x": np.array([1.0])}, ages={"leader": 0.01}))
    assert drain(source) == {}  # no leader yet: nothing to hold f1's position against
    with TelemetryWriter(run_dir / "agents" / "leader.telemetry") as w:
        for k in range(6):
            w.write(tick_record(k * 0.1, {"x0": np.array([0.5])}))
    rows = drain(source)
    assert rows["f1"]["t"] == pytest.approx([k * 0.1 for k in range(6)])
    assert rows["f1"]["track"] == pytest.approx([0.5] * 6)
    assert all(math.isnan(v) for v in rows["f1"]["est"])  # no x0_hat in these records
    with TelemetryWriter(run_dir / "agents" / "leader.telemetry") as w:
        w.write(tick_record(1.0, {"x0": np.array([0.5])}))
    assert drain(source)["f1"]["t"] == pytest.approx([0.6, 0.7, 0.8, 0.9, 1.0])
    states = source.link_states()
    assert states[("leader", "f1")] == (0.01, "ok")
    assert states[("f2", "f1")] == (None, "none")


def test_a_simulate_directory_is_played_from_its_time_series(tmp_path: Path) -> None:
    out = tmp_path / "sim"
    lftrack.simulate("plane-random-20", out=out, duration=1.0)
    ts, _ = load_npz(out / "timeseries.npz")
    source = ViewSource(out, load_scenario(out), step=ts["t"][1] - ts["t"][0])
    rows = drain(source)
    assert len(rows) == 21 and rows["f7"]["t"] == pytest.approx(ts["t"].tolist())
    assert rows["f7"]["py"] == pytest.approx(ts["x"][:, 6, 1].tolist())  # dim 2: the second component
    assert rows["f7"]["track"] == pytest.approx(np.linalg.norm(ts["x"][:, 6] - ts["x0"], axis=1).tolist())


def test_link_health_is_judged_in_sender_periods() -> None:
    assert [link_health(a, 0.01) for a in (None, math.nan, 0.02, 0.1, 0.5)] == ["none", "none", "ok", "late", "stale"]


def test_the_view_waits_between_polls_in_proportion_to_how_long_one_took(virtual_dir: Path,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """A poll that takes long (a loaded machine, a busy run) pushes the next one out to BUSY_GAP times its
    duration, so the server's loop stays free to serve the page; a quick one comes back after POLL_MS."""
    from bokeh.document import Document

    from lftrack.agents.view import app

    clock = iter([0.0, 0.01, 100.0, 103.0])  # a first poll of 10 ms, a second of 3 s
    monkeypatch.setattr(app.time, "perf_counter", lambda: next(clock))
    doc = Document()
    app.build_document(doc, virtual_dir)
    (first,) = doc.session_callbacks
    assert first.timeout == app.POLL_MS
    doc.remove_timeout_callback(first)
    first.callback()  # what the server would run after the timeout: the second poll
    (second,) = doc.session_callbacks
    assert second.timeout == round(app.BUSY_GAP * 3000) > app.POLL_MS


def test_a_poll_that_fails_is_logged_once_and_the_next_one_still_comes(virtual_dir: Path,
                                                                      monkeypatch: pytest.MonkeyPatch,
                                                                      caplog: pytest.LogCaptureFixture) -> None:
    """A poll that raises (a file that vanished, a bug) must not stop the page's updates for good."""
    from bokeh.document import Document

    from lftrack.agents.view import app

    doc = Document()
    app.build_document(doc, virtual_dir)

    def broken(self: ViewSource) -> None:
        raise OSError("telemetry vanished")

    monkeypatch.setattr(ViewSource, "poll", broken)
    for _ in range(3):
        (pending,) = doc.session_callbacks
        doc.remove_timeout_callback(pending)
        with caplog.at_level("ERROR", logger="lftrack.view"):
            pending.callback()  # raises nothing: logged
    (after,) = doc.session_callbacks  # and the next poll is scheduled all the same
    assert after.timeout == app.POLL_MS
    failures = [r for r in caplog.records if "poll of" in r.getMessage()]
    assert len(failures) == 1 and "telemetry vanished" in (failures[0].exc_text or "")
