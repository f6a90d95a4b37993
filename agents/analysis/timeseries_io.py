"""Save and load run timeseries as ``.npz`` (lossless, with metadata) or ``.csv`` (one row per step).

CSV columns: ``t``; then the 1-D and leader signals (``x0``, ``v0``, ``u0``), then per follower
``<id>_<key>`` (``f1_x``, ``f1_u``, ``f1_x0_hat``, ...). When ``dim > 1`` each column name gets a
component suffix ``_<k>`` (``x0_0``, ``f1_x_1``). Values are written with 17 significant digits so a
CSV round trip is exact; NaN is written as ``nan``.
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from ._common import (
    FOLLOWER_KEYS,
    LEADER_KEYS,
    TimeseriesError,
    atomic_open,
    follower_array,
    follower_ids,
    leader_array,
    time_array,
    to_jsonable,
)

__all__ = ["META_KEY", "load_csv", "load_npz", "save_csv", "save_npz"]

META_KEY = "__meta__"
"""Name of the 0-d string array holding the JSON-encoded metadata inside an ``.npz``."""


def _ordered_keys(ts: Mapping[str, np.ndarray]) -> list[str]:
    return ["t", *(k for k in ts if k != "t")]


def save_npz(path: str | os.PathLike[str], ts: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> None:
    """Write every array of ``ts`` by name (``"t"`` first) plus ``meta`` as JSON, atomically."""
    time_array(ts)
    if META_KEY in ts:
        raise TimeseriesError(f"timeseries key {META_KEY!r} is reserved for the metadata")
    arrays = {k: np.asarray(ts[k]) for k in _ordered_keys(ts)}
    arrays[META_KEY] = np.array(json.dumps(to_jsonable(meta, nan_to_none=False), default=str))
    with atomic_open(path, "wb") as fh:
        np.savez(fh, **arrays)


def load_npz(path: str | os.PathLike[str]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a file written by :func:`save_npz`; returns ``(ts, meta)`` (``meta`` is ``{}`` if absent)."""
    with np.load(path, allow_pickle=False) as data:
        ts = {k: data[k] for k in data.files if k != META_KEY}
        meta = json.loads(str(data[META_KEY][()])) if META_KEY in data.files else {}
    return ts, meta


def _columns(ts: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> list[tuple[str, np.ndarray]]:
    """``(name, (T,) values)`` for every CSV column, in order."""
    t = time_array(ts)
    leader: list[tuple[str, np.ndarray]] = []
    follower: dict[str, np.ndarray] = {}
    for key in _ordered_keys(ts)[1:]:
        raw = np.asarray(ts[key], dtype=float)
        if key in FOLLOWER_KEYS or (key not in LEADER_KEYS and raw.ndim == 3):
            follower[key] = follower_array(ts, key)
        elif raw.ndim == 1 and key not in LEADER_KEYS:
            if raw.shape != t.shape:
                raise TimeseriesError(f"{key!r} has shape {raw.shape}, expected (T={t.size},)")
            leader.append((key, raw))
        else:
            a = leader_array(ts, key)
            leader += [(key if a.shape[1] == 1 else f"{key}_{k}", a[:, k]) for k in range(a.shape[1])]
    cols: list[tuple[str, np.ndarray]] = [("t", t), *leader]
    n = max((a.shape[1] for a in follower.values()), default=0)
    for i, fid in enumerate(follower_ids(meta, n)):
        for key, a in follower.items():
            if a.shape[1] != n:
                raise TimeseriesError(f"{key!r} has {a.shape[1]} followers, other signals have {n}")
            dim = a.shape[2]
            cols += [(f"{fid}_{key}" if dim == 1 else f"{fid}_{key}_{k}", a[:, i, k]) for k in range(dim)]
    return cols


def save_csv(path: str | os.PathLike[str], ts: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> None:
    """Write ``ts`` as CSV with a header row and one row per time step, atomically.

    Follower ids come from ``meta["followers"]`` (default ``f1..fN``).
    """
    cols = _columns(ts, meta)
    values = np.column_stack([c for _, c in cols])
    with atomic_open(path, "w") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow([name for name, _ in cols])
        writer.writerows([format(v, ".17g") for v in row] for row in values)


def _split_component(name: str, dim: int) -> tuple[str, int] | None:
    """``(key, component)`` of a column name, or ``None`` if it has no ``_<k>`` suffix."""
    if dim == 1:
        return name, 0
    base, _, k = name.rpartition("_")
    return (base, int(k)) if base and k.isdigit() and int(k) < dim else None


def load_csv(path: str | os.PathLike[str], meta: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Read a CSV written by :func:`save_csv` back into a timeseries.

    ``meta`` supplies ``"followers"`` (the column prefixes) and ``"dim"`` (default 1). Follower
    signals come back as ``(T, N, dim)``, leader signals (``x0``, ``v0``, ``u0`` and, when
    ``dim > 1``, any column with a component suffix) as ``(T, dim)``, other columns as ``(T,)``.
    """
    with open(path, encoding="utf-8", newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows or not rows[0] or rows[0][0] != "t":
        raise TimeseriesError(f"{os.fspath(path)!r} is not an lftrack CSV: the first column must be 't'")
    header = rows[0]
    body = np.array(rows[1:], dtype=float).reshape(len(rows) - 1, len(header))
    dim = int(meta.get("dim", 1))
    fids = [str(f) for f in meta.get("followers", [])]
    ts: dict[str, np.ndarray] = {"t": body[:, 0]}
    leader: dict[str, np.ndarray] = {}
    follower: dict[str, np.ndarray] = {}
    for j, name in enumerate(header[1:], start=1):
        fid = max((f for f in fids if name.startswith(f"{f}_")), key=len, default=None)
        split = _split_component(name if fid is None else name[len(fid) + 1 :], dim)
        if fid is not None and split is not None:
            key, k = split
            arr = follower.setdefault(key, np.full((body.shape[0], len(fids), dim), np.nan))
            arr[:, fids.index(fid), k] = body[:, j]
        elif split is not None and (dim > 1 or name in LEADER_KEYS):
            key, k = split
            leader.setdefault(key, np.full((body.shape[0], dim), np.nan))[:, k] = body[:, j]
        else:
            ts[name] = body[:, j]
    return {**ts, **leader, **follower}
