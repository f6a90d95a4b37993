"""The live terminal summary of ``lftrack run`` and ``lftrack collect``: one line per agent while the run goes.

On a terminal the block (a header with the run's progress, then one line per agent: ticks on time, message
age, last tracking error, last event) is redrawn in place; otherwise one plain line at most every
``every_plain`` seconds (default 5), so a log is not flooded. It reads the agents' telemetry files as they
grow (:class:`~lftrack.agents.runtime.live.TelemetryTail`: bounded reads, only the new bytes). It has the
interface of :class:`~lftrack.agents.progress.Progress` (``update(done, extra)``, ``close()``), which it
replaces while a run is followed. ``from_end``: skip what the files hold already (a reused telemetry folder).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TextIO

from lftrack.agents.progress import format_seconds
from lftrack.agents.runtime.live import LiveAgent, LiveRun, TelemetryTail

__all__ = ["LiveSummary", "agent_line", "plain_line"]


def _ms(seconds: float | None) -> str:
    return "   -  " if seconds is None else f"{1000 * seconds:5.0f}ms"


def _pct(fraction: float | None) -> str:
    return "   -  " if fraction is None else f"{100 * fraction:5.1f}%"


def agent_line(name: str, live: LiveAgent, width: int = 8) -> str:
    """``f1       t=  3.20  ticks   320  on time  99.4%  age max   12ms  |x-x0| 0.0123  fault lost f2->f1``."""
    t = "     -" if live.t is None else f"{live.t:6.2f}"
    err = "     -" if live.error is None else f"{live.error:.4g}"
    tail = f"  {live.event}" if live.event else ""
    done = "  (ended)" if live.stopped else ""
    return (f"{name:<{width}} t={t}  ticks {live.ticks:6d}  on time {_pct(live.on_time_fraction)}  "
            f"age max {_ms(live.max_age)}  |x-x0| {err:>8}{done}{tail}")


def plain_line(run: LiveRun) -> str:
    """All agents on one line: ``leader 100/99.5% | f1 98/97.0% 12ms e=0.012 | ...`` (ticks/on time, age, error)."""
    parts = []
    for name, live in run.agents.items():
        bits = [f"{name} {live.ticks}/{_pct(live.on_time_fraction).strip()}"]
        if live.max_age is not None:
            bits.append(f"{1000 * live.max_age:.0f}ms")
        if live.error is not None:
            bits.append(f"e={live.error:.3g}")
        parts.append(" ".join(bits))
    return " | ".join(parts)


class LiveSummary:
    """Follow the telemetry files ``folder/<agent>.telemetry`` of ``agents`` and show them on ``stream``."""

    def __init__(self, folder: Path, agents: list[str], total: float, label: str, *,
                 rates: Mapping[str, float] | None = None, speed: float | None = None,
                 stream: TextIO | None = None, tty: bool | None = None, every: float = 0.5,
                 every_plain: float = 5.0, enabled: bool | None = None, from_end: bool = False) -> None:
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        forced = os.environ.get("LFTRACK_PROGRESS")
        self.enabled = enabled if enabled is not None else forced != "0"
        order = sorted(agents, key=lambda a: (a != "leader", a))  # the leader first: followers' errors need it
        self.tails = {a: TelemetryTail(Path(folder) / f"{a}.telemetry", from_end=from_end) for a in order}
        self.run = LiveRun(order, rates=rates, speed=speed)
        self.total, self.label = max(total, 1e-12), label
        self.every = every if self.tty else every_plain
        self._start = time.monotonic()
        self._last = -float("inf")
        self._drawn = 0  # lines of the block on screen (terminal mode)
        self._done = 0.0

    def poll(self) -> None:
        for agent, tail in self.tails.items():
            self.run.update(agent, tail.poll())

    def lines(self, done: float, extra: str = "") -> list[str]:
        elapsed = format_seconds(time.monotonic() - self._start)
        head = f"{self.label}: t = {done:.1f} / {self.total:g} s ({100 * min(done / self.total, 1):.0f}%), {elapsed}"
        width = max(len(a) for a in self.tails) if self.tails else 8
        return [head + (f"  {extra}" if extra else ""),
                *(agent_line(a, live, width) for a, live in self.run.agents.items())]

    def update(self, done: float, extra: str = "") -> None:
        now = time.monotonic()
        self._done = done
        if not self.enabled or now - self._last < self.every:
            return
        self._last = now
        self.poll()
        self._draw(done, extra)

    def _draw(self, done: float, extra: str) -> None:
        if self.tty:
            up = f"\x1b[{self._drawn}F" if self._drawn else "\r"
            block = self.lines(done, extra)
            self.stream.write(up + "".join(f"\x1b[2K{line}\n" for line in block))
            self._drawn = len(block)
        else:
            self.stream.write(f"{self.label} t={done:.1f}/{self.total:g}s {plain_line(self.run)}"
                              + (f" {extra}" if extra else "") + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.poll()
            self._draw(self._done, "")

    def __enter__(self) -> LiveSummary:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
