"""``lftrack collect`` bookkeeping: telemetry segments of restarted agents, this run's records, outages,
and the ``--require-tracking`` check (no Docker needed: the coordination is replaced by a stub)."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.analysis.timeseries_io import load_npz
from lftrack.agents.cli import build_parser
from lftrack.agents.runtime import collect
from lftrack.agents.runtime.collect import (
    CollectOptions,
    _message_gaps,
    _of_run,
    _outages,
    collect_to_dir,
    read_segments,
    tracking_errors,
    tracks_within,
)
from lftrack.agents.runtime.telemetry import TelemetryWriter
from lftrack.scenarios import Scenario


def _segment(path: Path, t0: float, ticks: range, *, clean: bool) -> None:
    with TelemetryWriter(path) as w:
        w.write({"k": "event", "t": 0.0, "what": "start", "agent": "f3", "t0": t0, "duration": 60.0, "speed": 2.0})
        for k in ticks:
            w.write({"k": "tick", "t": k / 100, "late": 0.0, "v": {"x": [1.0]}, "age": {"f2": 0.01 * (k % 7)}})
        if clean:
            w.write({"k": "stats", "t": ticks[-1] / 100, "sent": {}, "received": {}, "rejected": {}})


def test_a_torn_record_between_two_starts_loses_nothing_of_the_second_segment(tmp_path: Path) -> None:
    path = tmp_path / "f3.telemetry"
    _segment(path, 100.0, range(0, 40), clean=False)
    tick = msgpack.packb({"k": "tick", "t": 0.4, "late": 0.0, "v": {"x": [2.0]}, "age": {}})
    with open(path, "ab") as f:
        f.write(tick[: len(tick) // 2])  # SIGKILL in the middle of a write
    _segment(path, 100.0, range(90, 120), clean=True)
    segments = read_segments(path)
    assert [len([r for r in s if r["k"] == "tick"]) for s in segments] == [40, 30]
    assert segments[1][-1]["k"] == "stats"


def test_only_segments_of_this_run_are_kept(tmp_path: Path) -> None:
    path = tmp_path / "f3.telemetry"
    _segment(path, 50.0, range(0, 10), clean=True)  # an earlier run on the same volume
    _segment(path, 100.0, range(0, 10), clean=False)
    _segment(path, 100.0, range(30, 40), clean=True)  # restarted, same t0
    kept = _of_run(read_segments(path), 100.0)
    assert len(kept) == 2 and all(s[0]["t0"] == 100.0 for s in kept)


def test_outages_pair_lost_with_alive_within_the_run() -> None:
    events = [{"t": None, "agent": "f1", "what": "alive"},
              {"t": 12.0, "agent": "f1", "what": "lost"},
              {"t": 20.5, "agent": "f1", "what": "alive"},
              {"t": 40.0, "agent": "f3", "what": "lost"},
              {"t": 60.01, "agent": "f1", "what": "lost"}]  # the end of the run
    assert _outages(events, 60.0) == {"f1": [{"lost": 12.0, "back": 20.5, "gap_s": 8.5}],
                                      "f3": [{"lost": 40.0, "back": None, "gap_s": 20.0}]}


def test_message_gaps_report_the_longest_silence_per_link() -> None:
    records = {"f2": [{"k": "tick", "t": 1.0, "age": {"f1": 0.01}}, {"k": "tick", "t": 9.0, "age": {"f1": 7.5}},
                      {"k": "event", "t": 9.5}, {"k": "tick", "t": 10.0, "age": {"f1": 0.02, "f3": 0.01}}]}
    assert _message_gaps(records) == {"f1->f2": {"max_age_s": 7.5, "at_t": 9.0},
                                      "f3->f2": {"max_age_s": 0.01, "at_t": 10.0}}


@pytest.mark.parametrize(("text", "value"), [("none", None), ("0.25", 0.25)])
def test_require_tracking_takes_a_bound_or_none(text: str, value: float | None) -> None:
    args = build_parser().parse_args(["collect", "--scenario", "paper-first-order", "--require-tracking", text])
    assert args.require_tracking == value


def _planar_scenario() -> Scenario:
    """The paper's ring in the plane (dim 2), 100 Hz, 25 s: long enough for a 20 s tail window and a start."""
    data = tomllib.loads(Path(scenarios.shipped()["paper-first-order"]).read_text())
    data.update(dim=2, duration=25.0)
    data["leader"]["input"] = [data["leader"]["input"], data["leader"]["input"]]
    data["initial"]["x"] = [[v, -v] for v in data["initial"]["x"]]
    data["runtime"]["rate_hz"] = 100.0
    return scenarios.parse(data, "<planar paper-first-order>")


OFFSET = {"f1": 0.1, "f2": 0.2, "f3": 0.3, "f4": 0.4, "f5": 0.5}  # |x_i - x0| in the tail, along (0.6, 0.8)


def _planar_telemetry(folder: Path, sc: Scenario, t0: float) -> None:
    """Ticks at 100 Hz: x0 on a circle; follower i at x0 + OFFSET_i (0.6, 0.8) after t = 3 s, 10 away before."""
    folder.mkdir()
    for agent in sc.agent_ids:
        with TelemetryWriter(folder / f"{agent}.telemetry") as w:
            w.write({"k": "event", "t": 0.0, "what": "start", "agent": agent, "t0": t0, "duration": 25.0,
                     "speed": 1.0})
            for k in range(2501):
                t = k / 100
                x0 = np.array([math.cos(0.1 * t), math.sin(0.1 * t)])
                if agent == "leader":
                    value = {"x0": x0.tolist()}
                else:
                    value = {"x": (x0 + (OFFSET[agent] * np.array([0.6, 0.8]) if t > 3.0 else 10.0)).tolist()}
                w.write({"k": "tick", "t": t, "late": 0.0, "v": value, "age": {}})
            w.write({"k": "stats", "t": 25.0, "sent": {}, "received": {}, "rejected": {}})


def test_require_tracking_judges_the_euclidean_norm_of_metrics_json(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """dim 2, per follower: max-abs per component says 0.8 c, the Euclidean norm c. With the bound 0.45 between
    them for f5 (0.4 < 0.45 < 0.5) the check fails, and tracking.json holds exactly metrics.json's values."""
    sc, t0 = _planar_scenario(), 1000.0
    _planar_telemetry(tmp_path / "telemetry", sc, t0)

    async def no_zenoh(*args: Any, **kwargs: Any) -> dict[str, Any]:
        return {"presence_s": 0.0, "events": [], "t0": t0, "start_resent": [], "not_stopped": []}

    monkeypatch.setattr(collect, "_coordinate", no_zenoh)
    opts = CollectOptions(run="planar", telemetry=tmp_path / "telemetry", out=tmp_path / "run", require_tracking=0.45)
    metrics, ok = collect_to_dir(sc, opts, zenoh_options=None)
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    tracking = json.loads((tmp_path / "run" / "tracking.json").read_text())
    assert not ok
    assert tracking["tail_max"] == saved["tracking"]["tail_max_per_follower"] == metrics["tracking_per_follower"]
    assert tracking["tail_s"] == saved["tracking"]["tail_window"] == 20.0
    assert tracking_errors(saved) == pytest.approx(OFFSET, abs=1e-9)
    assert max(tracking["tail_max"].values()) == pytest.approx(saved["tracking"]["tail_max"])
    assert tracks_within(tracking_errors(saved), 0.55) and not tracks_within(tracking_errors(saved), 0.45)
    ts, _ = load_npz(tmp_path / "run" / "timeseries.npz")  # what the old max-abs check would have said
    tail = ts["t"] >= ts["t"][-1] - 20.0
    max_abs = np.nanmax(np.abs(ts["x"] - ts["x0"][:, None, :]).max(axis=2)[tail], axis=0)
    assert max_abs == pytest.approx([0.8 * c for c in OFFSET.values()], abs=1e-9)
