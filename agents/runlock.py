"""Who owns a run directory: the owner record of ``status.json``, its liveness, the folder's lock, SIGTERM,
and the errors of a run directory that cannot be used (light: the CLI imports them before anything heavy).

Errors (exit code 2 in the CLI: the folder the user gave cannot be used)::

    RunDirError
     ├── RunDirInUse        another process holds the folder, or it holds an earlier run
     └── RunDirUnwritable   the folder cannot be created or written (read-only, a file, full, no permission)

The owner is ``{"pid", "host", "boot_id", "start_ticks"}``: the pid alone could be reused after a reboot or by
another process, so the boot id (``/proc/sys/kernel/random/boot_id``) and the process start time (field 22 of
``/proc/<pid>/stat``, clock ticks since boot) must match too. Where ``/proc`` is missing the pid is all there is.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import signal
import socket
import threading
from collections.abc import Iterator
from pathlib import Path
from types import FrameType
from typing import Any

__all__ = ["DirLock", "RunDirError", "RunDirInUse", "RunDirUnwritable", "interrupt_on_sigterm", "owner_alive",
           "owner_record"]


class RunDirError(Exception):
    """The run directory the user gave cannot be used; the message says why and what to do."""


class RunDirInUse(RunDirError):
    """Another process holds the run directory, or it holds an earlier run that must not be mixed or replaced."""


class RunDirUnwritable(RunDirError):
    """The run directory cannot be created or written."""


def _read(path: str) -> str | None:
    try:
        with open(path, encoding="ascii", errors="replace") as f:
            return f.read().strip()
    except OSError:
        return None


def _start_ticks(pid: int) -> int | None:
    stat = _read(f"/proc/{pid}/stat")
    if stat is None:
        return None
    try:
        return int(stat.rsplit(")", 1)[1].split()[19])  # field 22; the command name may hold spaces and ')'
    except (IndexError, ValueError):
        return None


def owner_record(pid: int | None = None) -> dict[str, Any]:
    """This process (or ``pid``) as the owner of a run directory."""
    pid = os.getpid() if pid is None else pid
    return {"pid": pid, "host": socket.gethostname(), "boot_id": _read("/proc/sys/kernel/random/boot_id"),
            "start_ticks": _start_ticks(pid)}


def owner_alive(owner: Any) -> bool | None:
    """Is the process of ``owner`` (an :func:`owner_record`) still running? ``None``: cannot tell from here
    (no owner recorded, or another host)."""
    if not isinstance(owner, dict) or not isinstance(owner.get("pid"), int) or owner["pid"] <= 0:
        return None
    if owner.get("host") != socket.gethostname():
        return None
    boot = _read("/proc/sys/kernel/random/boot_id")
    if owner.get("boot_id") and boot and owner["boot_id"] != boot:
        return False  # the machine restarted since
    try:
        os.kill(owner["pid"], 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # it exists, owned by someone else
    ticks = _start_ticks(owner["pid"])
    return not (owner.get("start_ticks") is not None and ticks is not None and ticks != owner["start_ticks"])


class DirLock:
    """An exclusive ``flock`` on ``folder/name``, taken without waiting; ``BlockingIOError`` when held elsewhere.

    The file descriptor is close-on-exec, so agent processes never inherit (and never hold) the lock."""

    def __init__(self, folder: Path, name: str) -> None:
        self.path = Path(folder) / name
        self._fd: int | None = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self._fd)
            self._fd = None
            raise
        with contextlib.suppress(OSError):  # informative only
            os.ftruncate(self._fd, 0)
            os.write(self._fd, f"{os.getpid()}\n".encode())

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def _raise_interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


@contextlib.contextmanager
def interrupt_on_sigterm() -> Iterator[None]:
    """While inside: SIGTERM raises ``KeyboardInterrupt`` like SIGINT does (main thread, default handler only),
    so a command stopped by either records ``interrupted``."""
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) != signal.SIG_DFL:
        yield
        return
    signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
