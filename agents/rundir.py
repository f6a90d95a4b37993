"""The run directory: what every run (ideal, distributed, virtual) leaves behind.

``status.json`` is written first with ``state = "running"`` and rewritten at the end as ``complete``,
``interrupted`` or ``failed`` with a reason, so a directory is never half-written without saying so. It also
lists the run's health ``warnings`` (:mod:`lftrack.agents.analysis.health`): a run is ``complete`` with
warnings, never silently fine.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from lftrack.agents.analysis import health as health_mod
from lftrack.agents.analysis import mcap_record, timeseries_io
from lftrack.agents.analysis import metrics as metrics_mod
from lftrack.agents.analysis import report as report_mod
from lftrack.agents.analysis.faults import read_fault_files

__all__ = ["RunDir", "RunDirInUse", "default_out_dir", "require_fresh_telemetry", "scenario_record"]


def default_out_dir(scenario_name: str, kind: str) -> Path:
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{scenario_name}-{kind}-{stamp}"


def scenario_record(scenario: Any) -> dict[str, Any]:
    """The scenario as run (JSON-ready)."""
    return {"name": scenario.name, "source": scenario.source, "algorithm": scenario.algorithm.name,
            "params": scenario.params.to_dict(), "assumed": scenario.assumed,
            "graph": {"followers": scenario.graph.n, "edges": [[i + 1, j + 1, w] for i, j, w in scenario.graph.edges],
                      "leader_weights": scenario.graph.b.tolist()},
            "file": scenario.raw}


def require_fresh_telemetry(path: Path) -> None:
    """Refuse a run directory that already holds agent telemetry (agents append: two runs would mix)."""
    agents = Path(path) / "agents"
    if agents.is_dir() and any(agents.glob("*.telemetry")):
        raise RunDirInUse(f"{path} already holds the telemetry of an earlier run ({agents}); "
                          "choose another --out, or remove it first")


class RunDirInUse(RuntimeError):
    """The run directory belongs to an earlier distributed run."""


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=_jsonable) + "\n")
    os.replace(tmp, path)


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


class RunDir:
    """Owner of one run directory; use as a context manager so the final state is always recorded."""

    def __init__(self, path: Path, kind: str) -> None:
        self.path = Path(path)
        self.kind = kind
        self.path.mkdir(parents=True, exist_ok=True)
        self.warnings: list[str] = []  # the health warnings of the results, once written
        self.set_state("running")

    def set_state(self, state: str, detail: str = "") -> None:
        _write_json(self.path / "status.json", {
            "state": state, "kind": self.kind, "detail": detail, "warnings": list(self.warnings),
            "updated": datetime.now(UTC).isoformat(timespec="seconds")})

    def write_json(self, name: str, data: Any) -> Path:
        _write_json(self.path / name, data)
        return self.path / name

    def write_results(self, ts: Mapping[str, np.ndarray], meta: dict[str, Any], *,
                      ideal: Mapping[str, np.ndarray] | None = None,
                      metrics: Mapping[str, Any] | None = None,
                      extra_metrics: Mapping[str, Any] | None = None,
                      extra_sections: dict[str, str] | None = None, figures: bool = True,
                      baseline: Mapping[str, np.ndarray] | None = None,
                      events: list[Mapping[str, Any]] | None = None) -> dict[str, Any]:
        """Time series (npz + csv + run.mcap), metrics.json, figures, report.md. Returns the metrics.

        ``metrics`` are the run's metrics when already computed (a distributed run's ``analyse_run``);
        by default they are computed here (``compute_metrics``, and ``deviation_from_ideal`` with ``ideal``).
        ``metrics["health"]`` is computed here when missing (``baseline``: the no-observer baseline run to
        compare with). ``extra_metrics`` join them either way. The health warnings go to ``status.json``.
        ``events``: the agents' event records, for ``run.mcap``.
        """
        timeseries_io.save_npz(self.path / "timeseries.npz", ts, meta)
        timeseries_io.save_csv(self.path / "timeseries.csv", ts, meta)
        mcap_record.write_mcap(self.path / "run.mcap", ts, meta, read_fault_files(self.path)[1], events or ())
        if metrics is None:
            metrics = metrics_mod.compute_metrics(ts, meta)
            if ideal is not None:
                metrics["deviation_from_ideal"] = metrics_mod.deviation_from_ideal(ts, ideal)
        written = {**metrics, **(extra_metrics or {})}
        if "health" not in written:
            written["health"] = health_mod.assess(ts, written, meta, baseline=baseline)
        self.warnings = [w["message"] for w in written["health"]["warnings"]]
        metrics_mod.write_metrics(self.path / "metrics.json", written)
        if figures:
            from lftrack.agents.analysis import plots

            plots.plot_all(ts, meta, self.path, ideal=ideal)
        report_mod.write_report(self.path, written, meta, extra_sections)
        return written

    def __enter__(self) -> RunDir:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: object) -> None:
        if exc_type is None:
            self.set_state("complete")
        elif issubclass(exc_type, KeyboardInterrupt):
            self.set_state("interrupted", "stopped by SIGINT/SIGTERM before the results were written")
        else:
            self.set_state("failed", f"{exc_type.__name__}: {exc}")
