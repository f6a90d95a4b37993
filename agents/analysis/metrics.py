"""Error signals, settling times and run metrics for leader-follower tracking runs.

The quantities follow the paper's Section 5 discussion: position tracking ``|x_i - x0|``
(``follower-dynamics-first``), velocity tracking ``|v_i - v0|``, and the observers' estimation
errors ``|x0_hat_i - x0|`` (``postion-filter-first``), ``|u0_hat_i - u0|`` (``u0-estimation-first``,
``u0-estimation-second``), ``|v0_hat_i - v0|`` (``v0-estimation``) and ``|v_hat_i - v_i|``
(``vi-estimation``). Norms are Euclidean over ``dim``; NaN (no data yet) propagates.

Steady-state values are judged over one tail window, :data:`TAIL_WINDOW_S` seconds before the last
sample (:func:`tail_mask`). It is clipped to the run: a run shorter than the window is judged over its
whole length, while ``tail_window`` in the metrics still reports the nominal window.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ._common import (
    TimeseriesError,
    atomic_open,
    follower_array,
    follower_ids,
    leader_array,
    nanmax,
    time_array,
    to_jsonable,
)

__all__ = [
    "QUANTITIES",
    "TAIL_WINDOW_S",
    "compute_metrics",
    "deviation_from_ideal",
    "error_signals",
    "settling_time",
    "tail_mask",
    "tail_per_follower",
    "write_metrics",
]

TAIL_WINDOW_S: float = 20.0
"""The steady-state window, simulated seconds before the end: every tail max, d growth and tracking check."""

PAPER_ESTIMATES: Mapping[str, str] = {"x0_hat": "x0", "u0_hat": "u0", "v0_hat": "v0", "v_hat": "v"}
"""Estimate -> estimated quantity of the paper's observers: the default when a run declares none."""


def quantities(estimates: Mapping[str, str] | None = None) -> tuple[tuple[str, str, str], ...]:
    """``(quantity, follower key, reference key)``: tracking, velocity and one ``<ref>_estimation`` per
    estimate (an algorithm's :attr:`~lftrack.agents.core.algorithm.Algorithm.estimates`, in a run's
    ``meta["estimates"]``); a reference such as ``v`` is the follower's own signal."""
    est = PAPER_ESTIMATES if estimates is None else estimates
    return (("tracking", "x", "x0"), ("velocity", "v", "v0"),
            *((f"{ref}_estimation", key, ref) for key, ref in est.items()))


QUANTITIES = quantities()
_LEADER = frozenset({"x0", "v0", "u0"})


def error_signals(ts: Mapping[str, np.ndarray],
                  estimates: Mapping[str, str] | None = None) -> dict[str, np.ndarray]:
    """Per-follower error norms, each ``(T, N)``, for every quantity whose keys are present.

    Keys of the result are those of :func:`quantities` (``"tracking"``, ``"velocity"``, ...).
    """
    out: dict[str, np.ndarray] = {}
    for name, key, ref in quantities(estimates):
        if key not in ts or ref not in ts:
            continue
        a = follower_array(ts, key)
        b = leader_array(ts, ref)[:, None, :] if ref in _LEADER else follower_array(ts, ref)
        if a.shape[2] != b.shape[2] or (ref not in _LEADER and a.shape != b.shape):
            raise TimeseriesError(f"{key!r} has shape {a.shape} but {ref!r} has {b.shape}; dims must match")
        out[name] = np.sqrt(np.sum((a - b) ** 2, axis=2))
    return out


def _check_time(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size == 0:
        raise TimeseriesError(f"time must have shape (T,) with T >= 1, got {t.shape}")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0):
        raise TimeseriesError("time must be finite and non-decreasing; sort the samples by time first")
    return t


def settling_time(t: np.ndarray, err: np.ndarray, threshold: float) -> float | None:
    """Earliest time after which ``max_i err_i`` stays strictly below ``threshold`` to the end.

    Parameters
    ----------
    t : (T,) non-decreasing times.
    err : (T,) or (T, N) error norms; NaN counts as "not settled".
    threshold : positive bound.

    Returns
    -------
    The grid time of the first sample of the final below-threshold stretch, ``t[0]`` if the error
    is below throughout, or ``None`` if the last sample is not below.
    """
    t = _check_time(t)
    e = np.asarray(err, dtype=float)
    if e.ndim == 1:
        e = e[:, None]
    if e.ndim != 2 or e.shape[0] != t.size:
        raise TimeseriesError(f"err must have shape (T={t.size},) or (T, N), got {np.shape(err)}")
    # NaN compares False, so a sample with any NaN follower is "not below".
    below = np.all(e < threshold, axis=1) if e.shape[1] else np.zeros(t.size, dtype=bool)
    if not below[-1]:
        return None
    above = np.flatnonzero(~below)
    return float(t[0] if above.size == 0 else t[above[-1] + 1])


def tail_mask(t: np.ndarray, tail: float = TAIL_WINDOW_S) -> np.ndarray:
    """``(T,)`` bool: the samples of the tail window ``[max(t[0], t[-1] - tail), t[-1]]`` (clipped to the run)."""
    t = _check_time(t)
    if not tail >= 0:
        raise ValueError(f"the tail window must be >= 0 seconds, got {tail!r}")
    return t >= t[-1] - tail


def tail_per_follower(t: np.ndarray, err: np.ndarray,
                      tail: float = TAIL_WINDOW_S) -> tuple[list[float], list[float]]:
    """Per follower over the tail window: the max of ``err`` (NaN ignored) and the fraction of finite samples.

    Parameters
    ----------
    t : (T,) non-decreasing times.
    err : (T, N) error norms, NaN where a follower had no data.
    tail : window length in seconds (see :func:`tail_mask`).

    Returns
    -------
    ``(tail_max, coverage)``, each of length ``N``: ``tail_max[i]`` is NaN when follower ``i`` has no
    finite sample in the window; ``coverage[i] == 1.0`` exactly when every sample there is finite.
    """
    e = np.asarray(err, dtype=float)
    if e.ndim != 2 or e.shape[0] != np.size(t):
        raise TimeseriesError(f"err must have shape (T={np.size(t)}, N), got {e.shape}")
    window = e[tail_mask(t, tail)]
    return [nanmax(col) for col in window.T], [float(np.isfinite(col).mean()) for col in window.T]


def _threshold_key(th: float) -> str:
    return f"{th:g}"


def compute_metrics(
    ts: Mapping[str, np.ndarray],
    meta: Mapping[str, Any],
    *,
    thresholds: Sequence[float] = (0.2, 0.05, 0.01),
    tail: float = TAIL_WINDOW_S,
) -> dict[str, Any]:
    """JSON-ready metrics of one run.

    Per quantity of :func:`error_signals`: ``settling_time`` (by threshold, keys like ``"0.05"``),
    ``tail_max`` (max over followers and ``t >= t_end - tail``, see :func:`tail_mask`), ``tail_window``,
    ``final_max``, and per follower id (:func:`tail_per_follower`) ``tail_max_per_follower`` and
    ``tail_coverage_per_follower`` (the fraction of finite samples in the window).
    With an adaptive gain ``d`` (``adaptive-gain``): ``d.final`` per follower (max over dim),
    ``d.max`` and ``d.growth_last_tail`` = ``d(t_end) - d(t_end - tail)`` per follower. Also the run
    description (``algorithm``, ``order``, ``params``, ``duration``, ``dt``, ``method``, ...).
    NaN values stay ``float("nan")``; :func:`write_metrics` turns them into ``null``.
    """
    t = _check_time(time_array(ts))
    t_end = float(t[-1])
    in_tail = tail_mask(t, tail)
    out: dict[str, Any] = {}
    n_followers = 0
    for name, err in error_signals(ts, meta.get("estimates")).items():
        n_followers = err.shape[1]
        ids = follower_ids(meta, n_followers)
        per_max, coverage = tail_per_follower(t, err, tail)
        out[name] = {
            "settling_time": {_threshold_key(th): settling_time(t, err, th) for th in thresholds},
            "tail_max": nanmax(err[in_tail]),
            "tail_window": float(tail),
            "final_max": nanmax(err[-1]),
            "tail_max_per_follower": dict(zip(ids, per_max, strict=True)),
            "tail_coverage_per_follower": dict(zip(ids, coverage, strict=True)),
        }
    if "d" in ts:
        d = follower_array(ts, "d")
        n_followers = d.shape[1]
        start = np.empty(d.shape[1:])
        for i, k in np.ndindex(*d.shape[1:]):
            start[i, k] = np.interp(max(t_end - tail, float(t[0])), t, d[:, i, k])
        out["d"] = {
            "final": [nanmax(row) for row in d[-1]],
            "max": nanmax(d),
            "growth_last_tail": [nanmax(row) for row in d[-1] - start],
            "tail_window": float(tail),
        }
    dt = meta.get("dt")
    if dt is None:
        dt = float(np.median(np.diff(t))) if t.size > 1 else math.nan
    out.update(
        algorithm=meta.get("algorithm"),
        order=meta.get("order"),
        scenario=meta.get("scenario"),
        dim=meta.get("dim"),
        followers=follower_ids(meta, n_followers) if n_followers else list(meta.get("followers", [])),
        params=to_jsonable(meta.get("params", {}), nan_to_none=False),
        duration=t_end - float(t[0]),
        dt=float(dt),
        method=meta.get("method"),
        thresholds=[float(th) for th in thresholds],
    )
    return out


def _interp_onto(t: np.ndarray, t_ref: np.ndarray, a_ref: np.ndarray) -> np.ndarray:
    """Per-component linear interpolation of ``a_ref`` (T_ref, N, dim) onto ``t``; NaN outside."""
    out = np.empty((t.size, *a_ref.shape[1:]))
    for i, k in np.ndindex(*a_ref.shape[1:]):
        out[:, i, k] = np.interp(t, t_ref, a_ref[:, i, k], left=math.nan, right=math.nan)
    return out


def _max_rms(norms: np.ndarray) -> dict[str, float | int]:
    ok = ~np.isnan(norms)
    n = int(ok.sum())
    rms = float(np.sqrt(np.mean(norms[ok] ** 2))) if n else math.nan
    return {"max": nanmax(norms), "rms": rms, "samples": n}


def deviation_from_ideal(
    ts: Mapping[str, np.ndarray],
    ideal_ts: Mapping[str, np.ndarray],
    *,
    followers: Sequence[str] | None = None,
) -> dict[str, Any]:
    """How far a run's follower signals are from an ideal run's.

    The ideal run is interpolated (linearly, per component) onto the run's time grid; samples outside
    the ideal time range or with NaN are skipped. For each follower key present in both runs
    (``x``, ``v``, ``u``, the estimates; not the adaptive gain ``d``) the result holds ``max`` and ``rms``
    (over samples) of the
    Euclidean difference norm, the number of compared ``samples``, and the same per follower under
    ``per_follower`` (names from ``followers``, default ``f1..fN``).
    """
    t = _check_time(time_array(ts))
    t_ref = _check_time(time_array(ideal_ts))
    out: dict[str, Any] = {}
    for key in ts:
        if key in ("t", "d") or key in _LEADER or key not in ideal_ts:
            continue
        a, ref = follower_array(ts, key), follower_array(ideal_ts, key)
        if a.shape[1:] != ref.shape[1:]:
            raise TimeseriesError(f"{key!r}: run has (N, dim) = {a.shape[1:]}, ideal has {ref.shape[1:]}")
        norms = np.sqrt(np.sum((a - _interp_onto(t, t_ref, ref)) ** 2, axis=2))
        names = list(followers) if followers is not None else follower_ids(None, a.shape[1])
        if len(names) != a.shape[1]:
            raise TimeseriesError(f"{len(names)} follower names given for {a.shape[1]} followers")
        entry: dict[str, Any] = _max_rms(norms)
        entry["per_follower"] = {name: _max_rms(norms[:, i]) for i, name in enumerate(names)}
        out[key] = entry
    return out


def write_metrics(path: str | os.PathLike[str], metrics: Mapping[str, Any]) -> None:
    """Write ``metrics`` as indented JSON with sorted keys, NaN/inf as ``null``, atomically."""
    text = json.dumps(to_jsonable(metrics), sort_keys=True, indent=2, allow_nan=False, default=str)
    with atomic_open(path, "w") as fh:
        fh.write(text + "\n")
