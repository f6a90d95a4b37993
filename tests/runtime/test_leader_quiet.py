"""No jump in a follower's estimates when the leader values it uses switch on or off.

``u0_hat = z + b l x0`` (first order) and ``v0_hat = z + b l x0`` (second order) used to jump by ``b l x0``
when a follower first heard its leader (at tick 1: 5.0 with ``x0(0) = 5``), when ``max_age`` dropped the
leader's value (8.18) and when it heard the leader again (8.18 and 60.6, second order). The algorithm's
``rebase`` now moves ``z`` instead: the largest tick-to-tick change is 0.006 (first order) and 0.03 (second).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.core.algorithms import ALGORITHMS
from lftrack.agents.core.params import Params
from lftrack.agents.runtime.agent import FollowerCore
from lftrack.agents.runtime.virtual import simulate_virtual
from lftrack.transport.faults import Crash, FaultModel
from lftrack.transport.wire import Message

RUN = "quiet"
X0 = 5.0  # the leader's x0(0): far from 0, so b l x0 is a visible jump


def _largest_step(name: str, *, rebase: bool) -> tuple[float, dict]:
    """Leader at x0(0) = 5, max_age 0.5 s, the leader down from 15 s to 25 s: f1's largest change per tick."""
    sc = scenarios.load(name)
    alg = sc.algorithm if rebase else dataclasses.replace(sc.algorithm, rebase=None)
    sc = dataclasses.replace(sc, algorithm=alg, leader=dataclasses.replace(sc.leader, x0=np.array([X0])),
                             runtime=dataclasses.replace(sc.runtime, rate_hz=100.0, max_age=0.5))
    run = simulate_virtual(sc, duration=40.0, faults=FaultModel(crashes=(Crash("leader", 15.0, restart=25.0),)),
                           progress=False)
    estimate = "u0_hat" if sc.algorithm.order == 1 else "v0_hat"
    values = np.array([r["v"][estimate][0] for r in run.records["f1"] if r["k"] == "tick"])
    stats = run.records["f1"][-1]
    return float(np.abs(np.diff(values)).max()), stats


@pytest.mark.parametrize("name", ["paper-first-order", "paper-second-order"])
def test_no_jump_when_the_leader_is_first_heard_lost_and_heard_again(name: str) -> None:
    largest, stats = _largest_step(name, rebase=True)
    assert stats["k"] == "stats" and stats["expired"] == 1  # the leader's value was dropped once, for age
    assert largest < 0.1  # measured 0.006 / 0.03; b l x0 is 5 to 8 here


def test_without_rebase_the_estimate_jumps_by_b_l_x0() -> None:
    largest, _ = _largest_step("paper-first-order", rebase=False)
    assert largest > 0.9 * X0


def _core(name: str) -> FollowerCore:
    return FollowerCore(RUN, "f1", ALGORITHMS[name], Params(), 1.0, {"f2": 1.0}, np.zeros(1), np.zeros(1),
                        max_age=0.05)


def _leader(seq: int, t: float) -> Message:
    return Message(RUN, "leader", "f1", seq, t, {"x0": np.array([X0]), "u0": np.array([0.3])})


@pytest.mark.parametrize("name", ["first-order", "first-order-simplified"])
def test_the_first_tick_sets_the_initial_condition_later_changes_are_continuous(name: str) -> None:
    heard_at_once = _core(name)
    heard_at_once.on_message(_leader(0, 0.0), 0.0)
    heard_at_once.tick(0.0)
    assert heard_at_once.telemetry()["u0_hat"][0] == pytest.approx(X0)  # u0_hat(0) = z(0) + b l x0(0), as printed

    core = _core(name)
    core.tick(0.0)
    assert core.telemetry()["u0_hat"][0] == 0.0  # nothing heard: z(0)
    for k in range(1, 4):  # heard from tick 1 on: no jump to b l x0
        core.on_message(_leader(k, k * 0.01), k * 0.01)
        core.tick(k * 0.01)
        assert abs(core.telemetry()["u0_hat"][0]) < 0.05
    before = core.telemetry()["u0_hat"][0]
    for k in range(4, 14):  # the leader goes quiet: dropped after max_age
        core.tick(k * 0.01)
        assert abs(core.telemetry()["u0_hat"][0] - before) < 0.05
        before = core.telemetry()["u0_hat"][0]
    assert core.statistics().expired == 1
