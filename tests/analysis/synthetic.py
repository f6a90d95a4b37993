"""Synthetic runs with known error signals, shaped like the lftrack timeseries contract."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

RunFactory = Callable[..., tuple[dict[str, np.ndarray], dict[str, Any]]]


def make_run(
    *,
    order: int = 1,
    n: int = 3,
    dim: int = 1,
    steps: int = 201,
    duration: float = 10.0,
    hats: bool = True,
    gain: bool = True,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Leader ``x0 = sin t``; every follower signal is its reference plus ``exp(-t) * offset_i``."""
    t = np.linspace(0.0, duration, steps)
    k = np.arange(dim)
    x0 = np.sin(t[:, None] + k)
    v0 = np.cos(t[:, None] + k)
    u0 = -np.sin(t[:, None] + k) if order == 2 else v0
    offsets = np.arange(1, n + 1, dtype=float)[None, :, None] * np.ones((1, 1, dim))
    decay = np.exp(-t)[:, None, None] * offsets

    def follower(ref: np.ndarray) -> np.ndarray:
        return ref[:, None, :] + decay

    ts: dict[str, np.ndarray] = {"t": t, "x0": x0, "u0": u0, "x": follower(x0), "u": follower(u0)}
    if order == 2:
        ts["v0"] = v0
        ts["v"] = follower(v0)
    if hats:
        ts["x0_hat"] = follower(x0)
        ts["u0_hat"] = follower(u0)
        if order == 2:
            ts["v0_hat"] = follower(v0)
            ts["v_hat"] = ts["v"] + decay
    if gain:
        ts["d"] = np.broadcast_to((1.0 - np.exp(-t))[:, None, None], (steps, n, dim)).copy()
    meta: dict[str, Any] = {
        "algorithm": "yan-fang" if hats else "baseline",
        "order": order,
        "followers": [f"f{i + 1}" for i in range(n)],
        "dim": dim,
        "params": {"l": 1.0, "c": 0.5, "tau": 1.0, "k1": 2.0},
        "assumed": {"k1": {"value": 2.0, "reason": "not stated in Section 5"}},
        "dt": duration / (steps - 1),
        "method": "rk4",
        "scenario": "synthetic",
    }
    return ts, meta
