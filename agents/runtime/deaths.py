"""Agents that died during a run: one ``died`` event each, so the run directory is written from what survived.

An agent process that exits before the end (killed, crashed, out of disk) leaves its telemetry up to its last
flush (at most :class:`~lftrack.agents.runtime.telemetry.TelemetryWriter`'s ``flush_every`` lost). The launcher
(exit codes) and the collector (a segment without its closing ``stats`` record) describe each such agent by::

    {"k": "event", "what": "died", "t": <simulated time of its last record>, "agent": id, "reason": str,
     "exit_code": int | None, "signal": "SIGKILL" | None, "ticks": int, "seen_lost_t": float | None}

and append it to the agent's records: the merged time series is NaN after ``t`` (the merge holds values for
about a tick only), the figures shade it like a crash for good, the health check does not count the gap as
missing data, ``report.md`` names the agent and the time, and ``status.json`` says ``degraded``.
"""

from __future__ import annotations

import signal
from collections.abc import Mapping, MutableMapping, Sequence
from typing import Any

__all__ = ["EXIT_REASONS", "died_event", "exit_reason", "mark_deaths", "summary"]

EXIT_REASONS = {1: "crashed (an error, see its log)", 2: "refused its arguments or scenario",
                3: "stopped early (SIGINT/SIGTERM, or its coordinator was gone)",
                4: "diverged (non-finite estimates)", 5: "could not write its telemetry (disk full or unwritable)"}
"""What an agent's exit code means (:mod:`lftrack.agents.runtime.process`)."""


def exit_reason(code: int | None) -> str:
    """``killed by SIGKILL``, ``crashed (...)``, ``exit code 7``, or ``did not exit`` for ``None``."""
    if code is None:
        return "did not exit"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return EXIT_REASONS.get(code, f"exit code {code}")


def _last_t(records: list[dict[str, Any]]) -> float:
    times = [float(r["t"]) for r in records if isinstance(r.get("t"), int | float)]
    return max(times, default=0.0)


def died_event(agent: str, records: list[dict[str, Any]], *, exit_code: int | None, reason: str | None = None,
               seen_lost_t: float | None = None) -> dict[str, Any]:
    """The ``died`` event of ``agent`` from its ``records`` (see the module docstring)."""
    signal_name = None
    if exit_code is not None and exit_code < 0:
        try:
            signal_name = signal.Signals(-exit_code).name
        except ValueError:
            signal_name = str(-exit_code)
    return {"k": "event", "what": "died", "t": _last_t(records), "agent": agent,
            "reason": reason or exit_reason(exit_code), "exit_code": exit_code, "signal": signal_name,
            "ticks": sum(1 for r in records if r.get("k") == "tick"), "seen_lost_t": seen_lost_t}


def _first_lost(events: Sequence[Mapping[str, Any]], agent: str, duration: float) -> float | None:
    """When a coordinator saw ``agent``'s liveliness token go, during the run (simulated s)."""
    return next((e["t"] for e in events if e.get("agent") == agent and e.get("what") == "lost"
                 and e.get("t") is not None and 0.0 <= e["t"] < duration), None)


def mark_deaths(records: MutableMapping[str, list[dict[str, Any]]], exit_codes: Mapping[str, int | None],
                *, events: Sequence[Mapping[str, Any]] = (), duration: float,
                stopped_after_end: Sequence[str] = ()) -> list[dict[str, Any]]:
    """Append a ``died`` event to the records of every agent whose exit code is not 0; returns those events.

    ``events`` are the coordinator's liveliness events (``{"t", "agent", "what"}``), for ``seen_lost_t``.
    ``stopped_after_end``: agents the launcher had to signal after the end; one that had written its closing
    ``stats`` record (its run was complete, it hung on the way out) did not die. An agent that diverged (exit
    4) wrote its own ``diverged`` event: it is reported, not marked twice.
    """
    deaths = []
    for agent, code in exit_codes.items():
        mine = records.get(agent, [])
        if code == 0 or (agent in stopped_after_end and any(r.get("k") == "stats" for r in mine)
                         and not any(r.get("what") == "stopped early" for r in mine)):
            continue
        event = died_event(agent, mine, exit_code=code, seen_lost_t=_first_lost(events, agent, duration))
        if not any(r.get("k") == "event" and r.get("what") in ("died", "diverged") for r in mine):
            records[agent] = [*mine, event]
        deaths.append(event)
    return deaths


def summary(deaths: list[dict[str, Any]]) -> str:
    """One line for ``status.json`` and the CLI: ``f3 killed by SIGKILL at t = 4.21 s; ...``."""
    return "; ".join(f"{d['agent']} {d['reason']} at t = {d['t']:.2f} s (its last record)" for d in deaths)
