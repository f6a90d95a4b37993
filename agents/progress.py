"""A quiet one-line progress bar on stderr, throttled, with the time taken and an estimate of the time left (ETA,
linear in the work done); silent when stderr is not a terminal unless forced (``LFTRACK_PROGRESS=1``)."""

from __future__ import annotations

import os
import sys
import time
from typing import TextIO

__all__ = ["Progress", "eta_seconds", "format_seconds"]


def eta_seconds(elapsed: float, fraction: float) -> float | None:
    """Seconds left when ``fraction`` of the work took ``elapsed`` seconds (linear); ``None`` too early to tell."""
    if not 0.01 <= fraction < 1.0 or elapsed < 0.5:
        return None
    return elapsed * (1.0 - fraction) / fraction


def format_seconds(seconds: float) -> str:
    """``42s``, ``3m05s``, ``1h02m``."""
    s = max(0, round(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


class Progress:
    """``Progress(total, label)``; call ``update(done)``, then ``close()`` (or use as a context manager)."""

    def __init__(self, total: float, label: str, *, stream: TextIO | None = None, every: float = 0.2,
                 enabled: bool | None = None) -> None:
        self.total, self.label, self.every = max(total, 1e-12), label, every
        self.stream = stream or sys.stderr
        forced = os.environ.get("LFTRACK_PROGRESS")
        self.enabled = enabled if enabled is not None else (
            forced == "1" or (forced != "0" and self.stream.isatty()))
        self._last = 0.0
        self._start = time.monotonic()
        self._extra = ""

    def update(self, done: float, extra: str = "") -> None:
        now = time.monotonic()
        if not self.enabled or (now - self._last < self.every and done < self.total):
            return
        self._last, self._extra = now, extra
        frac = min(done / self.total, 1.0)
        bar = "#" * int(30 * frac)
        tail = f" {extra}" if extra else ""
        elapsed = now - self._start
        eta = eta_seconds(elapsed, frac)
        left = f" ETA {format_seconds(eta):>6}" if eta is not None else " " * 11
        self.stream.write(f"\r{self.label} [{bar:<30}] {100 * frac:5.1f}% {elapsed:6.1f}s{left}{tail}")
        self.stream.flush()

    def close(self, *, finished: bool = True) -> None:
        """End the line; ``finished``: show the bar full (not when the work was interrupted or failed)."""
        if self.enabled:
            if finished:
                self.update(self.total, self._extra)
            self.stream.write("\n")
            self.stream.flush()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        self.close(finished=exc_type is None)
