"""What the live view shows, read from a run directory while it grows (no Bokeh here: plain data, testable).

:class:`ViewSource` follows ``RUN_DIR/agents/<agent>.telemetry`` (:class:`~lftrack.agents.runtime.live.TelemetryTail`,
bounded reads of the new bytes); a run directory without telemetry (``lftrack simulate``) is played from its
``timeseries.npz``. Each :meth:`~ViewSource.poll` returns the rows added since the last one, decimated to one
per ``step`` simulated seconds per agent: the leader's ``x0``; per follower its position, ``|x_i - x0|``,
``|x0_hat_i - x0|``, ``d_i`` (largest component) and the age of each neighbour's value. A follower's row waits
until the leader's telemetry covers its time (the files flush at their own pace).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lftrack.agents.runtime.live import LiveRun, TelemetryTail
from lftrack.scenarios import Scenario, ScenarioError, parse

__all__ = ["Graph", "Update", "ViewSource", "link_health"]

MAX_PENDING = 20_000  # follower rows waiting for the leader's telemetry, per follower


@dataclass(frozen=True)
class Graph:
    """Who talks to whom: the agents, the directed links ``(src, dst)`` and each agent's tick period (s)."""

    agents: list[str]
    links: list[tuple[str, str]]
    period: dict[str, float]
    dim: int


def graph_of(scenario: Scenario) -> Graph:
    g = scenario.graph
    links = [(g.ids[j], g.ids[i]) for i in range(g.n) for j in g.neighbours(i)]
    links += [("leader", fid) for i, fid in enumerate(g.ids) if g.b[i] > 0]
    return Graph(scenario.agent_ids, sorted(set(links)),
                 {a: 1.0 / scenario.runtime.rate_of(a) for a in scenario.agent_ids}, scenario.dim)


def link_health(age: float | None, period: float) -> str:
    """``ok`` (the value used is at most 3 sender periods old), ``late`` (at most 20), ``stale``, ``none``."""
    if age is None or not math.isfinite(age):
        return "none"
    return "ok" if age <= 3 * period else "late" if age <= 20 * period else "stale"


@dataclass
class Update:
    """What one poll adds: rows per series name (columns of equal length), events, and the state now."""

    rows: dict[str, dict[str, list[Any]]] = field(default_factory=dict)
    events: list[dict[str, Any]] = field(default_factory=list)


def _vec(values: Mapping[str, Any], key: str) -> np.ndarray | None:
    try:
        a = np.asarray(values[key], dtype=float).ravel()
    except (KeyError, TypeError, ValueError):
        return None
    return a if a.size else None


def _num(x: float) -> float:
    return x if math.isfinite(x) else math.nan


def load_scenario(run_dir: Path) -> Scenario | None:
    """The scenario as run (``scenario.json``'s ``file``), or None while it is not written yet."""
    try:
        record = json.loads((Path(run_dir) / "scenario.json").read_text())
        return parse(record["file"], source=str(Path(run_dir) / "scenario.json"))
    except (OSError, ValueError, KeyError, TypeError, ScenarioError):
        return None


class ViewSource:
    """The rows and state of the live view of ``run_dir`` (see the module docstring)."""

    def __init__(self, run_dir: Path, scenario: Scenario, *, step: float | None = None,
                 max_bytes: int = 1 << 20, telemetry: Path | None = None) -> None:
        """``telemetry``: the folder of the agents' files (default ``run_dir/agents``; ``lftrack collect
        --telemetry``'s folder while a collected run goes)."""
        self.dir = Path(run_dir)
        self.telemetry = Path(telemetry) if telemetry is not None else self.dir / "agents"
        self.graph = graph_of(scenario)
        self.step = step or max(scenario.simulation.record_dt, scenario.duration / 2000)
        self.senders = {a: sorted(s for s, d in self.graph.links if d == a) for a in self.graph.agents}
        self.live = LiveRun(self.graph.agents, rates={a: 1 / p for a, p in self.graph.period.items()},
                            speed=scenario.runtime.speed)  # until an agent's start event says
        self.tails = {a: TelemetryTail(self.telemetry / f"{a}.telemetry", max_bytes=max_bytes)
                      for a in self.live.agents}  # the leader first (LiveRun keeps the order given)
        self._played = False  # a run directory without telemetry: timeseries.npz, played once
        self._last: dict[str, float] = {}
        self._pending: dict[str, list[tuple[float, Mapping[str, Any], Mapping[str, Any]]]] = {}

    def poll(self) -> Update:
        update = Update()
        for agent, records in self._new_records():
            n_events = len(self.live.events)
            self.live.update(agent, records)
            update.events += self.live.events[n_events:]
            for rec in records:
                if rec.get("k") == "tick" and isinstance(rec.get("t"), int | float):
                    self._row(agent, float(rec["t"]), rec)
        for agent in list(self._pending):
            self._flush(agent, update)
        return update

    def _new_records(self) -> Iterator[tuple[str, list[dict[str, Any]]]]:
        if self.telemetry.is_dir() or self._played:
            for agent, tail in self.tails.items():
                yield agent, tail.poll()
            return
        if (self.dir / "timeseries.npz").is_file():
            self._played = True
            yield from _records_from_npz(self.dir / "timeseries.npz").items()

    def _row(self, agent: str, t: float, rec: Mapping[str, Any]) -> None:
        if t < self._last.get(agent, -math.inf) + self.step - 1e-9:
            return
        values, ages = rec.get("v"), rec.get("age")
        if not isinstance(values, Mapping):
            return
        self._last[agent] = t
        pending = self._pending.setdefault(agent, [])
        pending.append((t, values, ages if isinstance(ages, Mapping) else {}))
        del pending[:-MAX_PENDING]

    def _flush(self, agent: str, update: Update) -> None:
        pending = self._pending[agent]
        if agent == "leader":
            rows = update.rows.setdefault("leader", {"t": [], "px": [], "py": []})
            for t, values, _ in pending:
                x0 = _vec(values, "x0")
                if x0 is not None:
                    _position(rows, t, x0)
            pending.clear()
            return
        covered = self.live.leader_end if self.live.leader_end is not None else -math.inf
        leader_done = self.live.agents["leader"].stopped
        keep = []
        cols = ["t", "px", "py", "track", "est", "d", *(f"age_{s}" for s in self.senders[agent])]
        rows = update.rows.setdefault(agent, {c: [] for c in cols})
        for t, values, ages in pending:
            if t > covered and not leader_done:
                keep.append((t, values, ages))
                continue
            x0, x, x0_hat, d = (self.live.leader_x0(t), _vec(values, "x"), _vec(values, "x0_hat"),
                                _vec(values, "d"))
            if x is None:
                continue
            _position(rows, t, x)
            ok = x0 is not None and x0.shape == x.shape
            rows["track"].append(_num(float(np.linalg.norm(x - x0))) if ok else math.nan)
            est = x0 is not None and x0_hat is not None and x0_hat.shape == x0.shape
            rows["est"].append(_num(float(np.linalg.norm(x0_hat - x0))) if est else math.nan)
            rows["d"].append(_num(float(np.max(d))) if d is not None else math.nan)
            for s in self.senders[agent]:
                age = ages.get(s)
                rows[f"age_{s}"].append(float(age) if isinstance(age, int | float) else math.nan)
        self._pending[agent] = keep

    def link_states(self) -> dict[tuple[str, str], tuple[float | None, str]]:
        """Per directed link: the age of the value the receiver used last (s) and its :func:`link_health`."""
        out = {}
        for src, dst in self.graph.links:
            receiver = self.live.agents[dst]
            age = None if receiver.stopped else receiver.ages.get(src)
            out[(src, dst)] = (age, link_health(age, self.graph.period[src]))
        return out


def _position(rows: dict[str, list[Any]], t: float, x: np.ndarray) -> None:
    rows["t"].append(t)
    rows["px"].append(_num(float(x[0])))
    rows["py"].append(_num(float(x[1])) if x.size > 1 else math.nan)


def _records_from_npz(path: Path) -> dict[str, list[dict[str, Any]]]:
    """Tick records of every agent from a saved time series (a run directory without telemetry)."""
    from lftrack.agents.analysis._common import FOLLOWER_KEYS, follower_ids
    from lftrack.agents.analysis.timeseries_io import load_npz

    ts, meta = load_npz(path)
    t = ts["t"].tolist()
    out: dict[str, list[dict[str, Any]]] = {"leader": []}
    leader = {k: np.asarray(ts[k], dtype=float).reshape(len(t), -1) for k in ("x0", "v0", "u0") if k in ts}
    for j, tj in enumerate(t):
        out["leader"].append({"k": "tick", "t": tj, "v": {k: v[j].tolist() for k, v in leader.items()}})
    keys = [k for k in FOLLOWER_KEYS if k in ts]
    n = np.asarray(ts[keys[0]]).shape[1] if keys else 0
    arrays = {k: np.asarray(ts[k], dtype=float).reshape(len(t), n, -1) for k in keys}
    for i, fid in enumerate(follower_ids(meta, n)):
        out[fid] = [{"k": "tick", "t": tj, "v": {k: a[j, i].tolist() for k, a in arrays.items()}}
                    for j, tj in enumerate(t)]
    return out
