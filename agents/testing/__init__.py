"""Test helpers for lftrack users: run a scenario (in virtual time, with faults) and ask what happened.

The pytest plugin (:mod:`lftrack.agents.testing.plugin`, registered as ``lftrack`` through the ``pytest11`` entry
point) gives the fixture ``lftrack_run``, a wrapper around :func:`run`::

    def test_survives_loss(lftrack_run):
        result = lftrack_run("paper-first-order", faults={"default": {"loss": 0.2}}, duration=40)
        assert tail_error(result) < 1.0
        assert result.events("peer_lost") == []
        assert health_warnings(result, ignore=["d_unbounded"]) == []

``faults`` is ``None`` (the scenario's own ``[network]`` table), a ``[network]``-style dict, or a
:class:`~lftrack.transport.faults.FaultModel` (``FaultModel.none()`` for a clean network).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from lftrack.agents.analysis.metrics import error_signals, tail_per_follower
from lftrack.agents.api import RunResult, resolve_faults
from lftrack.agents.api import run_scenario as run

__all__ = ["RunResult", "d_growth", "health_warnings", "loss_rate", "ratio_to_ideal", "resolve_faults", "run",
           "tail_error", "tracking_error", "window_error"]


def tracking_error(result: RunResult, followers: Sequence[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(t, |x_i - x0|)``: the grid ``(T,)`` and the error per follower ``(T, N)`` (NaN where no data).

    ``followers`` selects columns (ids like ``"f3"``), e.g. to leave out one that crashed for good.
    """
    ts = result.timeseries
    err = error_signals({k: ts[k] for k in ("t", "x", "x0")})["tracking"]  # the norm of metrics.json
    if followers is not None:
        ids = result.scenario.graph.ids
        err = err[:, [ids.index(f) for f in followers]]
    return ts["t"], err


def window_error(result: RunResult, start: float, end: float) -> np.ndarray:
    """Max tracking error per follower over ``[start, end)``, shape ``(N,)`` (NaN if a follower is NaN)."""
    t, err = tracking_error(result)
    return err[(t >= start) & (t < end)].max(axis=0)


def tail_error(result: RunResult, tail: float | None = None, followers: Sequence[str] | None = None) -> float:
    """Steady tracking error: max over followers of ``|x_i - x0|`` over the tail window.

    By default the window of the run's metrics (``metrics["tracking"]["tail_max_per_follower"]``); give
    ``tail`` (seconds) for another, computed the same way (:func:`~lftrack.agents.analysis.tail_per_follower`).
    ``inf`` if any value is not finite (a diverged follower, or one without data: crashed and not restarted,
    or the leader gone, so no ``x0``); pick ``followers`` to leave some out.
    """
    if tail is None:
        tracking = result.metrics["tracking"]
        per, coverage = tracking["tail_max_per_follower"], tracking["tail_coverage_per_follower"]
    else:
        t, err = tracking_error(result)
        maxima, covered = tail_per_follower(t, err, tail)
        ids = result.scenario.graph.ids
        per, coverage = dict(zip(ids, maxima, strict=True)), dict(zip(ids, covered, strict=True))
    names = list(per) if followers is None else list(followers)
    unknown = sorted(set(names) - set(per))
    if unknown:
        raise ValueError(f"no followers {unknown} in this run; its followers are {list(per)}")
    if any(coverage[f] != 1.0 or per[f] is None or not math.isfinite(per[f]) for f in names):
        return float("inf")
    return float(max(per[f] for f in names))


def ratio_to_ideal(result: RunResult) -> float:
    """:func:`tail_error` over the ideal graph's, run with Euler at the agents' tick (the metrics' tail window).

    Both come from the run's metrics (``metrics["ideal"]["tracking_tail_max"]``, written for every distributed
    run by :func:`~lftrack.agents.runtime.results.analyse_run`).
    """
    ideal = result.metrics.get("ideal", {})
    if "tracking_tail_max" not in ideal:
        raise ValueError("these metrics carry no ideal tracking tail (metrics['ideal']['tracking_tail_max']); "
                         "analyse the run with lftrack.agents.runtime.results.analyse_run")
    tail = ideal["tracking_tail_max"]
    return tail_error(result) / (math.nan if tail is None else tail)


def d_growth(result: RunResult) -> float:
    """Growth of ``max_i d_i`` over the metrics' tail window (``metrics["d"]["growth_last_tail"]``)."""
    return float(max(result.metrics["d"]["growth_last_tail"]))


def health_warnings(result: RunResult, *, ignore: Sequence[str] = ()) -> list[str]:
    """The codes of the run's health warnings (``metrics["health"]``, as in ``status.json`` and ``report.md``),
    without those in ``ignore``: ``assert health_warnings(result, ignore=["d_unbounded"]) == []``."""
    health = result.metrics.get("health")
    if health is None:
        raise ValueError("these metrics carry no health (metrics['health']); analyse the run with "
                         "lftrack.agents.runtime.results.analyse_run")
    return [w["code"] for w in health["warnings"] if w["code"] not in ignore]


def loss_rate(result: RunResult, src: str | None = None, dst: str | None = None) -> float:
    """Measured loss from the agents' counters: ``1 - received / sent`` over the matching links."""
    sent = received = 0
    for agent in result.records:
        for peer, n in result.stats(agent).get("sent", {}).items():
            if src in (None, agent) and dst in (None, peer):
                sent += n
                received += result.stats(peer).get("received", {}).get(agent, 0)
    if not sent:
        raise ValueError(f"no messages were sent on {src or '*'} -> {dst or '*'}")
    return 1.0 - received / sent
