"""What the commands print after a run: its health warnings, a status other than ``complete``, how its agents were
laid out in processes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["layout_line", "print_health", "print_status"]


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


def layout_line(launcher: dict[str, Any]) -> str | None:
    """How a real run's agents shared processes (``metrics["launcher"]``), when some did: ``None`` otherwise."""
    groups = launcher.get("groups") or []
    if len(groups) == sum(map(len, groups)):
        return None
    cpus = launcher.get("cpus") or []  # per process, in the order of the groups
    return (f"layout: {sum(map(len, groups))} agents in {len(groups)} processes (up to {max(map(len, groups))} "
            f"each); {100 * launcher.get('between_processes', 0.0):.0f}% of the messages go between processes"
            + (f"; each on a CPU of its own ({', '.join(map(str, cpus))})" if cpus else ""))
