"""The run directory: what every run (ideal, distributed, virtual, sweep) leaves behind.

``status.json`` is written first with ``state = "running"`` and the ``owner`` (pid, host, boot id, process
start time), and rewritten at the end. States:

- ``complete``: the results are written (it lists the run's health ``warnings``,
  :mod:`lftrack.agents.analysis.health`: a run is ``complete`` with warnings, never silently fine);
- ``diverged``: the results are written, but a state is non-finite or overflowing
  (:mod:`lftrack.agents.analysis.divergence`; ``detail`` says where);
- ``degraded``: the results are written, but a process of the run died before the end (``detail`` says which
  and when; its data stops there);
- ``interrupted``: SIGINT or SIGTERM stopped the command;
- ``failed``: the results could not be produced or written (``detail`` gives the reason);
- ``abandoned``: never written by the owner: :func:`read_status` reports a ``running`` status whose owner is
  gone (killed with SIGKILL, machine restarted) as ``abandoned``, and records it when it can.

The owner holds ``.lftrack.lock`` (``flock``) while the run lasts: a second command into the same folder is
refused (:class:`RunDirInUse`), and so is a folder holding another kind of run unless ``force``.

Errors: :class:`~lftrack.agents.runlock.RunDirError` and its subclasses (exit code 2 in the CLI). An ``OSError``
later in the run (disk full while writing the results) ends it ``failed``, with the reason.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from lftrack.agents.analysis import divergence as divergence_mod
from lftrack.agents.analysis import health as health_mod
from lftrack.agents.analysis import mcap_record, timeseries_io
from lftrack.agents.analysis import metrics as metrics_mod
from lftrack.agents.analysis import report as report_mod
from lftrack.agents.analysis.faults import read_fault_files
from lftrack.agents.runlock import (
    DirLock,
    RunDirError,
    RunDirInUse,
    RunDirUnwritable,
    interrupt_on_sigterm,
    owner_alive,
    owner_record,
)

__all__ = ["LOCK_FILE", "RunDir", "RunDirError", "RunDirInUse", "RunDirUnwritable", "default_out_dir",
           "owner_alive", "read_status", "require_fresh_telemetry", "scenario_record"]

LOCK_FILE = ".lftrack.lock"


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
        state = (read_status(path) or {}).get("state", "unknown")
        raise RunDirInUse(f"{path} already holds the telemetry of an earlier run ({agents}, state {state}); "
                          "choose another --out, or remove it first")


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=_jsonable) + "\n")
    os.replace(tmp, path)


def _write_status(path: Path, data: Any) -> None:
    """Atomically when there is room; else in place, over the old file (a full disk: truncating frees its block)."""
    try:
        _write_json(path, data)
    except OSError:
        with contextlib.suppress(OSError):
            path.with_suffix(path.suffix + ".tmp").unlink()
        with open(path, "w", encoding="utf-8") as f:
            f.write(json.dumps(data, sort_keys=True, default=_jsonable) + "\n")


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def read_status(path: Path) -> dict[str, Any] | None:
    """``status.json`` of the run directory ``path`` (``None`` without one, or unreadable).

    A ``running`` status whose owner is gone (:func:`~lftrack.agents.runlock.owner_alive`) is returned as
    ``abandoned``, and recorded so when nobody holds the folder."""
    file = Path(path) / "status.json"
    try:
        status = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(status, dict):
        return None
    if status.get("state") == "running" and owner_alive(status.get("owner")) is False:
        owner = status["owner"]
        status = {**status, "state": "abandoned", "updated": _now(),
                  "detail": (f"its owner (pid {owner['pid']} on {owner.get('host')}, lftrack {status.get('kind')}) "
                             f"is gone since {status.get('updated')}: killed, or the machine restarted; the results "
                             "were never written")}
        with contextlib.suppress(OSError):
            lock = DirLock(Path(path), LOCK_FILE)
            try:
                _write_status(file, status)
            finally:
                lock.release()
    return status


def _refusal(path: Path, exc: OSError) -> RunDirUnwritable:
    what = "is a file, not a folder" if isinstance(exc, FileExistsError | NotADirectoryError) else (
        exc.strerror or str(exc))
    return RunDirUnwritable(f"cannot use {path} as the run directory: {what}; choose a writable folder with --out")


_GRAVITY = ("complete", "degraded", "diverged")  # the states of a clean end, from least to most grave


class RunDir:
    """Owner of one run directory; use as a context manager so the final state is always recorded.

    ``kind`` says what runs in it (``simulate``, ``run``, ``virtual``, ``collect``, ``sweep``, ...). The folder is
    refused while another process holds it, when it holds a run of another kind (unless ``force``), and with
    ``fresh`` when it already holds agent telemetry (:func:`require_fresh_telemetry`). Inside the ``with``
    block SIGTERM interrupts like SIGINT; :meth:`finish` sets the final state of a run that did not fail.
    """

    def __init__(self, path: Path, kind: str, *, force: bool = False, fresh: bool = False) -> None:
        self.path = Path(path)
        self.kind = kind
        self.warnings: list[str] = []  # the health warnings of the results, once written
        self.outcome: tuple[str, str] = ("complete", "")  # what a clean end records (see finish)
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            self._lock = DirLock(self.path, LOCK_FILE)
        except BlockingIOError:
            status = read_status(self.path) or {}
            owner = status.get("owner") or {}
            raise RunDirInUse(f"{self.path} is in use by another lftrack process (pid {owner.get('pid', '?')}, "
                              f"lftrack {status.get('kind', '?')}, since {status.get('updated', '?')}); wait for it "
                              "to end, or choose another --out") from None
        except OSError as exc:
            raise _refusal(self.path, exc) from None
        try:
            self._refuse_foreign(force)
            if fresh:
                require_fresh_telemetry(self.path)
            try:
                self.set_state("running")
            except OSError as exc:
                raise _refusal(self.path, exc) from None
        except BaseException:
            self._lock.release()
            raise
        self._signals = interrupt_on_sigterm()

    def _refuse_foreign(self, force: bool) -> None:
        previous = read_status(self.path)
        if previous is None or force or previous.get("kind") == self.kind:
            return
        hint = ", pass --force to replace it" if self.kind == "simulate" else ""
        raise RunDirInUse(f"{self.path} holds an earlier lftrack {previous.get('kind')} run (state "
                          f"{previous.get('state')}); choose another --out{hint}, or remove it first")

    def set_state(self, state: str, detail: str = "") -> None:
        _write_status(self.path / "status.json", {
            "state": state, "kind": self.kind, "detail": detail, "warnings": list(self.warnings),
            "owner": owner_record(), "updated": _now()})

    def finish(self, state: str, detail: str) -> None:
        """The state to record at a clean end instead of ``complete`` (``degraded`` or ``diverged``, with the
        reason); the graver one wins: ``diverged`` over ``degraded`` over ``complete``."""
        if _GRAVITY.index(state) >= _GRAVITY.index(self.outcome[0]):
            self.outcome = (state, detail)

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
        diverged = divergence_mod.divergence(ts, meta, metrics)
        if diverged:
            self.finish("diverged", diverged)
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
        self._signals.__enter__()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: object) -> None:
        self._signals.__exit__(None, None, None)
        try:
            if exc_type is None:
                self.set_state(*self.outcome)
            elif issubclass(exc_type, KeyboardInterrupt):
                self.set_state("interrupted", "stopped by SIGINT/SIGTERM before the results were written")
            elif isinstance(exc, OSError):  # disk full, folder removed or made read-only during the run
                self.set_state("failed", f"I/O error while writing {exc.filename or self.path}: "
                               f"{exc.strerror or exc}" + "".join(f"; {n}" for n in getattr(exc, "__notes__", [])))
                exc.add_note(f"while writing the run directory {self.path} (status.json: failed)")
            else:
                self.set_state("failed", f"{exc_type.__name__}: {exc}")
        except OSError as status_error:
            if exc is None:
                raise
            exc.add_note(f"{self.path / 'status.json'} could not be updated either: {status_error.strerror}")
        finally:
            self._lock.release()
