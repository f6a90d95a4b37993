"""Shared helpers for the analysis package: the timeseries contract, JSON conversion, atomic writes.

Error tree::

    ValueError
     └── TimeseriesError   a timeseries mapping violates the input contract (missing "t",
                           wrong shape, mismatched lengths); the message names the key and
                           the expected shape.

A run's timeseries is a ``Mapping[str, np.ndarray]``: ``"t"`` of shape ``(T,)``, leader signals
(``x0``, ``v0``, ``u0``) of shape ``(T, dim)`` and follower signals (``x``, ``v``, ``u``, hats, ``d``)
of shape ``(T, N, dim)``. NaN marks samples a distributed agent did not have yet.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = [
    "FOLLOWER_KEYS",
    "LEADER_KEYS",
    "TimeseriesError",
    "atomic_open",
    "follower_array",
    "follower_ids",
    "leader_array",
    "nanmax",
    "time_array",
    "to_jsonable",
]

LEADER_KEYS: tuple[str, ...] = ("x0", "v0", "u0")
"""Leader signals, each ``(T, dim)``."""

FOLLOWER_KEYS: tuple[str, ...] = ("x", "v", "u", "x0_hat", "u0_hat", "v0_hat", "v_hat", "d")
"""Follower signals, each ``(T, N, dim)``, in the order they are written and plotted."""


class TimeseriesError(ValueError):
    """A timeseries mapping violates the input contract (see the module docstring)."""


def time_array(ts: Mapping[str, np.ndarray]) -> np.ndarray:
    """Return ``ts["t"]`` as a float ``(T,)`` array, checking it is one-dimensional and non-empty."""
    if "t" not in ts:
        raise TimeseriesError('timeseries has no "t" key; pass the simulated time as ts["t"] of shape (T,)')
    t = np.asarray(ts["t"], dtype=float)
    if t.ndim != 1 or t.size == 0:
        raise TimeseriesError(f'ts["t"] must have shape (T,) with T >= 1, got shape {t.shape}')
    return t


def leader_array(ts: Mapping[str, np.ndarray], key: str) -> np.ndarray:
    """Return leader signal ``key`` as a float ``(T, dim)`` array; a ``(T,)`` array is read as dim 1."""
    t = time_array(ts)
    a = np.asarray(ts[key], dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or a.shape[0] != t.size:
        raise TimeseriesError(f"leader signal {key!r} must have shape (T={t.size}, dim), got {a.shape}")
    return a


def follower_array(ts: Mapping[str, np.ndarray], key: str) -> np.ndarray:
    """Return follower signal ``key`` as a float ``(T, N, dim)`` array; ``(T, N)`` is read as dim 1."""
    t = time_array(ts)
    a = np.asarray(ts[key], dtype=float)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[0] != t.size:
        raise TimeseriesError(f"follower signal {key!r} must have shape (T={t.size}, N, dim), got {a.shape}")
    return a


def follower_ids(meta: Mapping[str, Any] | None, n: int) -> list[str]:
    """Follower names from ``meta["followers"]`` when it has ``n`` entries, else ``f1..fn``."""
    names = (meta or {}).get("followers")
    if isinstance(names, Sequence) and not isinstance(names, str) and len(names) == n:
        return [str(x) for x in names]
    return [f"f{i + 1}" for i in range(n)]


def nanmax(a: np.ndarray | float) -> float:
    """Maximum ignoring NaN; NaN (without a warning) when nothing is finite."""
    arr = np.asarray(a, dtype=float)
    ok = ~np.isnan(arr)
    return float(np.max(arr[ok])) if ok.any() else math.nan


def to_jsonable(obj: Any, *, nan_to_none: bool = True) -> Any:
    """Convert ``obj`` to plain JSON types: numpy scalars/arrays to Python, tuples to lists.

    With ``nan_to_none`` non-finite floats become ``None`` (JSON ``null``).
    """
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v, nan_to_none=nan_to_none) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist(), nan_to_none=nan_to_none)
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v, nan_to_none=nan_to_none) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and nan_to_none and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


@contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "w") -> Iterator[IO[Any]]:
    """Open a temporary file next to ``path``; on success ``os.replace`` it onto ``path``.

    ``mode`` is ``"w"`` (text, UTF-8, ``\\n`` newlines) or ``"wb"``. On error the temporary file is
    removed and ``path`` is left untouched.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open mode must be 'w' or 'wb', got {mode!r}")
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        kwargs: dict[str, Any] = {} if mode == "wb" else {"encoding": "utf-8", "newline": ""}
        with os.fdopen(fd, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; results are meant to be shared
        os.replace(tmp, target)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
