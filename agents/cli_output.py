"""What the commands print after a run: its health warnings and a status other than ``complete``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["print_health", "print_status"]


def print_status(out: Path) -> None:
    """A run that did not end ``complete`` (``diverged``) says so, with the reason from ``status.json``."""
    import json

    status = json.loads((out / "status.json").read_text())
    if status["state"] != "complete":
        print(f"status: {status['state']}: {status['detail']}")


def print_health(metrics: dict[str, Any]) -> None:
    """The run's health warnings (``metrics["health"]``), after its summary table."""
    warnings = metrics.get("health", {}).get("warnings", [])
    print(f"health: {len(warnings)} warning(s), see report.md" if warnings else "health: OK, no warnings")
    for w in warnings:
        print(f"  warning ({w['code']}): {w['message']}")
