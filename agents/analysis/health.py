"""Run health: a run can be ``complete`` and still not fine. The checks a report leads with.

Every check is judged over the **steady window** (:func:`steady_window`): the last
:data:`~lftrack.agents.analysis.metrics.TAIL_WINDOW_S` seconds, but never more than the second half of the
run, so the start-up transient of a short run is not mistaken for its steady state.

Warnings (``code``: rule; thresholds are the module constants):

``diverged``
    ``|x_i - x0|`` is infinite somewhere in the steady window, or an agent stopped on non-finite estimates.
``missing_data``
    a follower has no data for part of the steady window that no injected crash or outage (its own, or the
    leader's, with its restart) explains: crashed for good, silent, or cut off.
``d_unbounded``
    adaptive gain growing without bound: for some follower the least-squares slope of ``d_i`` (max over
    components) over the steady window is at least :data:`D_RATE_WARN` per simulated second **and** not
    decelerating: the slope over the second half of the window is at least :data:`D_DECELERATION` times the
    slope over the first half (a gain that converges slows down; the discrete-time drift does not).
``worse_than_baseline``
    the steady tracking error (max over followers) exceeds that of the consensus baseline of the same order
    (no input observer; ``consensus-first-order`` / ``consensus-second-order``) on the ideal graph at the same
    tick, over the same window. Skipped when the algorithm is itself a baseline.
``late_ticks``
    an agent started fewer than :data:`ON_TIME_MIN` of its tick slots on time (missed slots count as late).
``late_substeps``
    an agent's late sub-steps (``stats`` counter ``late_steps``) exceed :data:`LATE_SUBSTEPS_MAX` of its ticks.
``under_attack``
    the agents refused messages (``metrics["security"]["under_attack"]``, from
    :func:`~lftrack.agents.runtime.results.security_summary`): forged traffic, agents of another run on the same
    network, or a run gone unstable; the numbers of the run include the effect.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ._common import follower_array, follower_ids, time_array
from .metrics import TAIL_WINDOW_S, error_signals

__all__ = ["BASELINES", "D_DECELERATION", "D_RATE_WARN", "LATE_SUBSTEPS_MAX", "ON_TIME_MIN", "assess",
           "baseline_name", "steady_max", "steady_window"]

D_RATE_WARN: float = 0.005
"""d_i growth rate (per simulated second) from which a non-decelerating gain is "growing without bound"."""
D_DECELERATION: float = 0.75
"""A gain is decelerating when its second-half slope is below this fraction of its first-half slope."""
ON_TIME_MIN: float = 0.95
"""Least share of tick slots an agent must start on time."""
LATE_SUBSTEPS_MAX: float = 0.05
"""Most late sub-steps per tick an agent may have."""

BASELINES: Mapping[int, str] = {1: "consensus-first-order", 2: "consensus-second-order"}
"""The no-observer baseline of each order."""


def baseline_name(algorithm: str | None, order: int | None) -> str | None:
    """The baseline to compare ``algorithm`` with, or ``None`` when it is one itself (or the order is unknown)."""
    if order not in BASELINES or algorithm in BASELINES.values():
        return None
    return BASELINES[order]


def steady_window(t: np.ndarray, tail: float = TAIL_WINDOW_S) -> float:
    """Length of the steady window of a run sampled at ``t``: ``min(tail, half the run)`` seconds."""
    t = np.asarray(t, dtype=float)
    return float(min(tail, 0.5 * (t[-1] - t[0]))) if t.size else 0.0


def _tracking(ts: Mapping[str, np.ndarray]) -> np.ndarray | None:
    return error_signals({k: ts[k] for k in ("t", "x", "x0") if k in ts}).get("tracking")


def steady_max(ts: Mapping[str, np.ndarray], window: float) -> float | None:
    """Max over followers of ``|x_i - x0|`` over the last ``window`` seconds, ignoring samples without data;
    ``None`` when nothing there is finite or something is infinite."""
    err = _tracking(ts)
    if err is None:
        return None
    t = time_array(ts)
    tail = err[t >= t[-1] - window]
    if np.isinf(tail).any() or not np.isfinite(tail).any():
        return None
    return float(np.nanmax(tail))


def _down(meta: Mapping[str, Any], agent: str, t_end: float, margin: float) -> list[tuple[float, float]]:
    """The windows in which ``agent`` was down by an injected crash or an outage (``meta["faults"]``)."""
    crashes = (meta.get("faults") or {}).get("crashes", [])
    return [(c["start"], (t_end if c["end"] is None else c["end"]) + margin) for c in crashes if c["agent"] == agent]


def _missing(ts: Mapping[str, np.ndarray], meta: Mapping[str, Any], ids: Sequence[str],
             window: float) -> dict[str, float]:
    """Per follower, the share of the steady window without data that no injected crash (its own, or the
    leader's) explains."""
    err = _tracking(ts)
    if err is None:
        return {}
    t = time_array(ts)
    in_window = t >= t[-1] - window
    step = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    margin = 3.0 * max(float(meta.get("dt") or 0.0), step)  # the merge holds ends and waits for a first tick
    leader_down = _down(meta, "leader", float(t[-1]), margin)
    out = {}
    for i, fid in enumerate(ids):
        gap = in_window & np.isnan(err[:, i])
        for a, b in leader_down + _down(meta, fid, float(t[-1]), margin):
            gap &= ~((t >= a) & (t <= b))
        if gap.any():
            out[fid] = float(gap.sum() / in_window.sum())
    return out


def _diverged(ts: Mapping[str, np.ndarray], metrics: Mapping[str, Any], window: float) -> list[str]:
    err = _tracking(ts)
    why = []
    if err is not None:
        t = time_array(ts)
        if np.isinf(err[t >= t[-1] - window]).any():
            why.append("|x_i - x0| is infinite")
    agents = ((metrics.get("network") or {}).get("agents") or {})
    gone = sorted(a for a, v in agents.items() if any(e.get("what") == "diverged" for e in v.get("events", [])))
    if gone:
        why.append(f"agent(s) {', '.join(gone)} stopped on non-finite estimates")
    return why


def _slope(t: np.ndarray, y: np.ndarray) -> float | None:
    ok = np.isfinite(y)
    if ok.sum() < 3 or np.ptp(t[ok]) <= 0:
        return None
    return float(np.polyfit(t[ok], y[ok], 1)[0])


def _d_growth(ts: Mapping[str, np.ndarray], ids: Sequence[str], window: float) -> dict[str, Any] | None:
    if "d" not in ts or window <= 0:
        return None
    t = time_array(ts)
    raw = follower_array(ts, "d")
    finite = np.isfinite(raw)
    if not finite.any():
        return None
    d = np.where(finite.any(axis=2), np.max(np.where(finite, raw, -np.inf), axis=2), np.nan)  # (T, N)
    start, mid = t[-1] - window, t[-1] - 0.5 * window
    whole, first, second = t >= start, (t >= start) & (t < mid), t >= mid
    per: dict[str, dict[str, float | None]] = {}
    for i, fid in enumerate(ids):
        per[fid] = {"rate": _slope(t[whole], d[whole, i]), "first_half": _slope(t[first], d[first, i]),
                    "second_half": _slope(t[second], d[second, i])}
    unbounded = [f for f, r in per.items() if _unbounded(r)]
    rates = [r["rate"] for r in per.values() if r["rate"] is not None]
    return {"rate_per_follower": {f: r["rate"] for f, r in per.items()},
            "first_half_per_follower": {f: r["first_half"] for f, r in per.items()},
            "second_half_per_follower": {f: r["second_half"] for f, r in per.items()},
            "max_rate": max(rates) if rates else None, "unbounded": unbounded}


def _unbounded(r: Mapping[str, float | None]) -> bool:
    rate, first, second = r["rate"], r["first_half"], r["second_half"]
    if rate is None or first is None or second is None or rate < D_RATE_WARN:
        return False
    return not (first > 0 and second < D_DECELERATION * first)


def _timing(network: Mapping[str, Any] | None) -> dict[str, dict[str, Any]] | None:
    if not network:
        return None
    out = {}
    for agent, a in network.get("agents", {}).items():
        ticks = int(a.get("ticks", 0))
        late = int(a.get("late_substeps", 0))
        out[agent] = {"ticks": ticks, "on_time_fraction": a.get("on_time_fraction"),
                      "missed_ticks": int(a.get("missed_ticks", 0)), "late_substeps": late,
                      "late_substeps_per_tick": late / ticks if ticks else None}
    return out


def _fmt(v: float | None, spec: str = ".3g") -> str:
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def assess(ts: Mapping[str, np.ndarray], metrics: Mapping[str, Any], meta: Mapping[str, Any], *,
           baseline: Mapping[str, np.ndarray] | None = None) -> dict[str, Any]:
    """``metrics["health"]`` of a run (see the module docstring for every rule).

    Parameters
    ----------
    ts : the run's time series.
    metrics : its metrics so far (``tracking``, and ``network`` for a distributed run).
    meta : its description (``algorithm``, ``order``, ``followers``).
    baseline : the consensus baseline of the same order on the ideal graph at the same tick
        (:func:`baseline_name`), or ``None`` to skip that check.

    Returns
    -------
    ``window_s``, ``tracking_steady_max``, ``missing`` (share of the window per follower), ``d_growth`` (rates
    per follower in 1/s, ``max_rate``, ``unbounded`` followers), ``timing`` (per agent), ``baseline``,
    ``thresholds``, ``warnings`` (``[{"code", "message"}]``) and ``status`` (``"ok"`` or ``"warnings"``).
    No NaN anywhere: a value without data is ``None``.
    """
    t = time_array(ts)
    window = steady_window(t)
    ids = follower_ids(meta, follower_array(ts, "x").shape[1]) if "x" in ts else []
    warnings: list[dict[str, str]] = []

    def warn(code: str, message: str) -> None:
        warnings.append({"code": code, "message": message})

    steady = steady_max(ts, window)
    diverged = _diverged(ts, metrics, window)
    if diverged:
        warn("diverged", f"diverged in the last {window:g} s: " + "; ".join(diverged))
    missing = _missing(ts, meta, ids, window)
    if missing:
        warn("missing_data", f"no data for part of the last {window:g} s that no injected crash explains: " + ", ".join(
            f"{f} {100 * share:.2g}%" for f, share in missing.items()) + " (crashed for good, silent, or cut off)")
    growth = _d_growth(ts, ids, window)
    if growth and growth["unbounded"]:
        worst = max(growth["unbounded"], key=lambda f: growth["rate_per_follower"][f])
        warn("d_unbounded", (
            f"adaptive gain growing without bound: d_i rises {_fmt(growth['rate_per_follower'][worst])} /s over the "
            f"last {window:g} s ({worst}; {len(growth['unbounded'])} of {len(ids)} followers at >= {D_RATE_WARN:g} /s) "
            f"and is not slowing down ({_fmt(growth['first_half_per_follower'][worst])} /s, then "
            f"{_fmt(growth['second_half_per_follower'][worst])} /s); a finer tick or a [params.remedy] holds it"))
    base = _baseline(ts, meta, baseline, window, steady)
    if base.get("ratio") is not None and base["ratio"] > 1.0:
        warn("worse_than_baseline", (
            f"tracks worse than the no-observer baseline: steady max|x_i - x0| {_fmt(steady)} vs "
            f"{_fmt(base['tracking_steady_max'])} for {base['algorithm']} on the ideal graph at the same tick "
            f"(x{base['ratio']:.2f})"))
    timing = _timing(metrics.get("network"))
    for agent, a in (timing or {}).items():
        share = a["on_time_fraction"]
        if share is not None and share < ON_TIME_MIN:
            warn("late_ticks", f"{agent}: {100 * share:.1f}% of ticks on time (< {100 * ON_TIME_MIN:g}%), "
                               f"{a['missed_ticks']} missed; the machine cannot hold the tick rate")
        per_tick = a["late_substeps_per_tick"]
        if per_tick is not None and per_tick > LATE_SUBSTEPS_MAX:
            warn("late_substeps", f"{agent}: {a['late_substeps']} late sub-steps in {a['ticks']} ticks "
                                  f"({100 * per_tick:.1f}% > {100 * LATE_SUBSTEPS_MAX:g}%)")
    attack = _attack(metrics.get("security"))
    if attack:
        warn("under_attack", attack)
    return {"window_s": window, "tracking_steady_max": steady, "missing": missing, "d_growth": growth, "timing": timing,
            "baseline": base, "warnings": warnings, "status": "warnings" if warnings else "ok",
            "thresholds": {"d_rate_per_s": D_RATE_WARN, "d_deceleration": D_DECELERATION,
                           "on_time_min": ON_TIME_MIN, "late_substeps_max": LATE_SUBSTEPS_MAX,
                           "baseline_ratio_max": 1.0}}


def _attack(sec: Mapping[str, Any] | None) -> str | None:
    """The ``under_attack`` message: what was refused, by reason (starts apart), and samples dropped unread."""
    if not isinstance(sec, Mapping) or not sec.get("under_attack"):
        return None
    reasons = {**sec.get("rejected", {}), **{f"start: {k}": v for k, v in sec.get("control_rejected", {}).items()}}
    text = f"{sec.get('rejected_total', 0)} message(s) refused"
    text += " (" + ", ".join(f"{k} {v}" for k, v in reasons.items()) + ")" if reasons else ""
    if sec.get("overflowed"):
        text += f"; {sec['overflowed']} sample(s) dropped unread by agents that fell behind"
    return (f"this run was under attack (or shared its network with other agents, or went unstable): {text}; "
            "see the Security section, the numbers of this run include the effect")


def _baseline(ts: Mapping[str, np.ndarray], meta: Mapping[str, Any], baseline: Mapping[str, np.ndarray] | None,
              window: float, steady: float | None) -> dict[str, Any]:
    name = baseline_name(meta.get("algorithm"), meta.get("order"))
    if name is None:
        return {"algorithm": None, "skipped": "the algorithm is a baseline itself (or its order is unknown)"}
    if baseline is None:
        return {"algorithm": name, "skipped": "no baseline run given"}
    theirs = steady_max(baseline, window)
    ratio = steady / theirs if steady is not None and theirs else None
    return {"algorithm": name, "tracking_steady_max": theirs, "ratio": ratio}
