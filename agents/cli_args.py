"""argparse ``type=`` validators shared by every ``lftrack`` subcommand: a bad flag is an exit 2 that names the flag.

argparse turns an :class:`argparse.ArgumentTypeError` into ``lftrack X: error: argument --flag: <message>`` and
exit 2, before any work is done. Numbers are finite (``nan`` and ``inf`` are refused everywhere).
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
from pathlib import Path

__all__ = ["agent_id", "bound", "cfg_entry", "existing_file", "finite_float", "folder", "non_negative_float",
           "non_negative_int", "non_negatives", "out_dir", "out_file", "positive_float", "positive_floats",
           "positive_int", "probabilities", "run_id"]

Error = argparse.ArgumentTypeError


def finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise Error(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise Error(f"expected a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A duration, speed, rate or timeout: a finite number > 0."""
    value = finite_float(text)
    if not value > 0:
        raise Error(f"expected a number > 0, got {text!r}")
    return value


def non_negative_float(text: str) -> float:
    """A wait in seconds that may be zero: a finite number >= 0."""
    value = finite_float(text)
    if not value >= 0:
        raise Error(f"expected a number >= 0, got {text!r}")
    return value


def bound(text: str) -> float | None:
    """A positive bound, or ``none``."""
    return None if text.lower() == "none" else positive_float(text)


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise Error(f"expected an integer, got {text!r}") from None


def positive_int(text: str) -> int:
    """A count: an integer >= 1."""
    value = _integer(text)
    if value < 1:
        raise Error(f"expected an integer >= 1, got {text!r}")
    return value


def non_negative_int(text: str) -> int:
    """A seed: an integer >= 0."""
    value = _integer(text)
    if value < 0:
        raise Error(f"expected an integer >= 0, got {text!r}")
    return value


def _numbers(text: str, what: str, low: float, high: float) -> list[float]:
    values = [v.strip() for v in text.split(",")]
    if not text.strip() or any(not v for v in values):
        raise Error(f"expected comma-separated {what}, got {text!r}")
    out = [finite_float(v) for v in values]
    bad = [v for v in out if not low <= v <= high]
    if bad:
        raise Error(f"expected comma-separated {what}, got {bad[0]:g} in {text!r}")
    if len(set(out)) != len(out):
        raise Error(f"expected distinct values, got {text!r}")
    return out


def non_negatives(text: str) -> list[float]:
    """Delays in s: a comma list of finite numbers >= 0."""
    return _numbers(text, "numbers >= 0", 0.0, math.inf)


def positive_floats(text: str) -> list[float]:
    """Tick rates in Hz: a comma list of finite numbers > 0."""
    values = _numbers(text, "numbers > 0", 0.0, math.inf)
    if 0.0 in values:
        raise Error(f"expected comma-separated numbers > 0, got 0 in {text!r}")
    return values


def probabilities(text: str) -> list[float]:
    """Loss probabilities: a comma list of numbers in [0, 1]."""
    return _numbers(text, "probabilities in [0, 1]", 0.0, 1.0)


def folder(text: str) -> str:
    """An existing folder to read."""
    if not Path(text).is_dir():
        raise Error(f"no such folder: {text!r}")
    return text


def existing_file(text: str) -> str:
    """A file to read."""
    if not Path(text).is_file():
        raise Error(f"no such file: {text!r}")
    return text


def cfg_entry(text: str) -> str:
    """A zenoh ``KEY:VALUE`` entry."""
    key, sep, value = text.partition(":")
    if not sep or not key.strip() or not value.strip():
        raise Error(f"expected KEY:VALUE (VALUE in JSON5), e.g. transport/link/tx/lease:5000, got {text!r}")
    return text


def _writable(folder: Path) -> bool:
    """Can a folder be created in ``folder``? (Tried: permission bits lie to root, /proc and read-only mounts.)"""
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".lftrack-probe-", dir=folder))
    except OSError:
        return False
    return True


def _nearest_existing(path: Path) -> Path:
    path = path.absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def out_dir(text: str) -> str:
    """A run directory: a folder (existing or to be created) inside a writable folder; not an existing file."""
    path = Path(text)
    if not text.strip():
        raise Error("expected a folder, got an empty path")
    if path.exists() and not path.is_dir():
        raise Error(f"{text!r} is an existing file, not a folder; choose another path")
    base = _nearest_existing(path)
    if not base.is_dir():
        raise Error(f"{text!r} cannot be created: {str(base)!r} is a file, not a folder")
    if not _writable(base):
        raise Error(f"{str(base)!r} is not writable (read-only, or not a real folder); choose another path")
    return text


def out_file(text: str) -> str:
    """A file to write: not a folder, inside a writable folder (created if missing)."""
    path = Path(text)
    if not text.strip() or path.is_dir():
        raise Error(f"expected a file path, got the folder {text!r}")
    base = _nearest_existing(path.parent)
    if not base.is_dir() or not _writable(base):
        raise Error(f"cannot write {text!r}: {str(base)!r} is not a writable folder")
    return text


def run_id(text: str) -> str:
    """A run id (part of every Zenoh key of the run), as :func:`lftrack.transport.keys.validate_run_id` has it."""
    from lftrack.transport.keys import InvalidKeyError, validate_run_id

    try:
        return validate_run_id(text)
    except InvalidKeyError as exc:
        raise Error(str(exc)) from None


def agent_id(text: str) -> str:
    """An agent id, ``leader`` or ``f1``, ``f2``, ... (whether the scenario has it is checked once it is loaded)."""
    from lftrack.transport.keys import InvalidKeyError, validate_agent_id

    try:
        return validate_agent_id(text)
    except InvalidKeyError as exc:
        raise Error(str(exc)) from None
