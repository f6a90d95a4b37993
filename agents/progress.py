"""A quiet one-line progress bar on stderr, throttled; silent when stderr is not a terminal unless forced."""

from __future__ import annotations

import os
import sys
import time
from typing import TextIO

__all__ = ["Progress"]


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
        self.stream.write(f"\r{self.label} [{bar:<30}] {100 * frac:5.1f}% {now - self._start:6.1f}s{tail}")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.update(self.total, self._extra)
            self.stream.write("\n")
            self.stream.flush()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
