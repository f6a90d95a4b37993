"""The ``lftrack agent`` processes of this machine, found by their command lines (``/proc/<pid>/cmdline``).

For tests that kill, pause or count real agents: :func:`agent_processes` returns each agent process whose
arguments contain a marker (a run's ``--out`` folder, its run id), with its arguments, so a test can pick one
by ``--id`` or read the endpoint it listens on (``-l``), as a local attacker could.
"""

from __future__ import annotations

import os

__all__ = ["agent_processes", "argument_of"]


def _cmdline(pid: str) -> list[str]:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().decode(errors="replace").split("\0")
    except OSError:  # gone meanwhile, or not ours to read
        return []


def agent_processes(marker: str, agent: str | None = None) -> dict[int, list[str]]:
    """Pid -> arguments of every ``lftrack agent`` process with an argument containing ``marker`` (and, with
    ``agent``, the id ``--id agent``)."""
    found = {}
    for pid in filter(str.isdigit, os.listdir("/proc")):
        args = _cmdline(pid)
        if "agent" in args and any(marker in a for a in args) and (agent is None or argument_of(args, "--id") == agent):
            found[int(pid)] = args
    return found


def argument_of(args: list[str], flag: str) -> str | None:
    """The value after ``flag`` in ``args`` (None without it)."""
    return args[args.index(flag) + 1] if flag in args and args.index(flag) + 1 < len(args) else None
