"""Did a run leave the doubles? Then it ended ``diverged``, never ``complete`` with infinite metrics.

A run diverged when a recorded state or estimate is infinite, when ``|x_i - x0|`` overflows (two finite positions
of 1e308 apart), when an agent stopped on non-finite estimates, or, in an ideal run (which has no gaps), when a
value is NaN. A distributed run's merged series hold NaN where an agent had no data yet or was down: those are
gaps, judged by the health checks (``missing_data``), not divergence.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from ._common import time_array
from .metrics import error_signals

__all__ = ["divergence"]


def _first_bad(t: np.ndarray, name: str, values: np.ndarray, bad: np.ndarray, ids: list[str]) -> str:
    k = int(np.argmax(bad.reshape(bad.shape[0], -1).any(axis=1)))
    where = ""
    if values.ndim >= 2 and len(ids) == values.shape[1]:
        cols = np.flatnonzero(bad[k].reshape(values.shape[1], -1).any(axis=1))
        where = " of " + ", ".join(ids[c] for c in cols[:3]) + (" ..." if cols.size > 3 else "")
    return f"{name}{where} is {'infinite' if np.isinf(values[k]).any() else 'NaN'} from t = {t[k]:.4g} s"


def divergence(ts: Mapping[str, np.ndarray], meta: Mapping[str, Any],
               metrics: Mapping[str, Any] | None = None) -> str | None:
    """Why the run diverged (the first non-finite value per series, ``; ``-joined), or ``None`` if it did not."""
    t = time_array(ts)
    ideal = meta.get("kind") == "ideal"
    ids = list(meta.get("followers") or [])
    with np.errstate(all="ignore"):  # |x_i - x0| may overflow: that is what is looked for
        series = {k: np.asarray(v) for k, v in ts.items() if k != "t"}
        tracking = error_signals({k: ts[k] for k in ("t", "x", "x0") if k in ts}).get("tracking")
    if tracking is not None:
        series["|x_i - x0|"] = tracking
    why = []
    for name, values in series.items():
        if values.dtype.kind != "f" or values.ndim == 0 or values.shape[0] != t.size:
            continue
        bad = ~np.isfinite(values) if ideal else np.isinf(values)
        if bad.any():
            why.append(_first_bad(t, name, values, bad, ids if name != "x0" else []))
    agents = ((metrics or {}).get("network") or {}).get("agents") or {}
    gone = sorted(a for a, v in agents.items() if any(e.get("what") == "diverged" for e in v.get("events", [])))
    if gone:
        why.append(f"agent(s) {', '.join(gone)} stopped on non-finite estimates")
    return "; ".join(why) or None
