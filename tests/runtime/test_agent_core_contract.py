"""The agent-core contract (:class:`lftrack.agents.runtime.agent.AgentCore`), run against the leader and the
follower cores of every built-in algorithm."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.core.algorithms import ALGORITHMS
from lftrack.agents.runtime.agent import AgentCore, CoreStatistics, DivergedError, cores_for
from lftrack.transport.errors import WireError
from lftrack.transport.wire import Message

RUN = "contract"


def _scenario(algorithm: str) -> scenarios.Scenario:
    base = scenarios.load("paper-second-order" if ALGORITHMS[algorithm].order == 2 else "paper-first-order")
    return dataclasses.replace(base, algorithm=ALGORITHMS[algorithm])


@pytest.fixture(params=[(a, who) for a in sorted(ALGORITHMS) for who in ("leader", "f1", "f2")],
                ids=lambda p: f"{p[0]}-{p[1]}")
def core(request: pytest.FixtureRequest) -> AgentCore:
    algorithm, who = request.param
    return cores_for(_scenario(algorithm), RUN)[who]


def _fields(core: AgentCore, sender: str) -> tuple[str, ...]:
    alg = core.algorithm  # type: ignore[attr-defined]
    return alg.leader_fields if sender == "leader" else alg.shared


def _message(core: AgentCore, sender: str, seq: int, stamp: float, value: float = 0.5) -> Message:
    dim = core.state["x"].shape[0]  # type: ignore[attr-defined]
    return Message(RUN, sender, core.id, seq, stamp, {q: np.full(dim, value) for q in _fields(core, sender)})


def test_tick_sends_the_declared_fields_to_every_target_with_increasing_seq(core: AgentCore) -> None:
    first, second = core.tick(0.0), core.tick(0.01)
    declared = core.fields if core.id == "leader" else core.algorithm.shared  # type: ignore[attr-defined]
    for msgs, stamp in ((first, 0.0), (second, 0.01)):
        assert [m.dst for m in msgs] == list(core.targets)
        assert all(m.src == core.id and m.stamp == stamp and set(m.fields) == set(declared) for m in msgs)
    assert [m.seq for m in first] == [0] * len(first) and [m.seq for m in second] == [1] * len(second)


def test_telemetry_holds_the_recorded_signals(core: AgentCore) -> None:
    core.tick(0.0)
    expected = {"x0", "v0", "u0"} if core.id == "leader" else set(core.algorithm.recorded)  # type: ignore[attr-defined]
    assert set(core.telemetry()) == expected
    assert all(np.all(np.isfinite(v)) for v in core.telemetry().values())


def test_statistics_are_an_immutable_snapshot(core: AgentCore) -> None:
    before = core.statistics()
    assert isinstance(before, CoreStatistics) and before == CoreStatistics(0, 0, 0)
    with pytest.raises(AttributeError):
        before.stale = 3  # type: ignore[misc]
    if core.senders:
        sender = sorted(core.senders)[0]
        core.on_message(_message(core, sender, 1, 1.0), 1.0)
        core.on_message(_message(core, sender, 0, 0.5), 1.0)  # older: stale
        assert core.statistics().stale == 1 and before.stale == 0


def test_mailbox_keeps_the_newest_per_sender_and_ages_follow_stamps(core: AgentCore) -> None:
    if not core.senders:  # the leader hears nobody (the envelope check refuses every sender before this)
        assert core.on_message(Message(RUN, "f1", "leader", 0, 0.0, {"x": np.zeros(1)}), 0.0) is False
        assert core.ages(1.0) == {}
        return
    sender = sorted(core.senders)[0]
    assert core.on_message(_message(core, sender, 0, 0.2), 0.25)
    assert core.on_message(_message(core, sender, 1, 0.3), 0.35)  # replaces an unused value: overwritten
    assert core.on_message(_message(core, sender, 2, 0.3), 0.4)  # same stamp, later seq: newer
    assert not core.on_message(_message(core, sender, 2, 0.3), 0.4)  # a duplicate: stale
    assert not core.on_message(_message(core, sender, 9, 0.1), 0.4)  # an older stamp: stale
    assert core.ages(1.0) == {sender: pytest.approx(0.7)}
    assert core.statistics() == CoreStatistics(stale=2, overwritten=2, expired=0)


def test_wrong_fields_are_refused_with_a_wire_error(core: AgentCore) -> None:
    if not core.senders:
        return
    sender = sorted(core.senders)[0]
    dim = core.state["x"].shape[0]  # type: ignore[attr-defined]
    with pytest.raises(WireError) as info:
        core.on_message(Message(RUN, sender, core.id, 0, 0.0, {"zz": np.zeros(dim)}), 0.0)
    assert info.value.reason == "missing"
    with pytest.raises(WireError) as info:
        core.on_message(Message(RUN, sender, core.id, 0, 0.0, {q: np.zeros(dim + 1) for q in _fields(core, sender)}),
                        0.0)
    assert info.value.reason == "dim"


def test_restart_empties_the_mailbox_and_does_not_integrate_over_the_outage(core: AgentCore) -> None:
    for sender in core.senders:
        core.on_message(_message(core, sender, 0, 0.0), 0.0)
    core.tick(0.0)
    core.tick(0.01)
    held = {k: v.copy() for k, v in core.state.items()}  # type: ignore[attr-defined]
    before = core.telemetry()
    core.restart(5.0, resume=True, down_for=0.0)
    assert core.ages(5.0) == {}
    core.tick(5.0)  # first tick after the restart: no step over the 5 s down
    after = core.state  # type: ignore[attr-defined]
    assert all(np.array_equal(after[k], held[k]) for k in ("x", "v") if k in held)
    if core.id == "leader":
        assert all(np.array_equal(after[k], held[k]) for k in held)
    else:  # observations where they were: no step, and no jump now that the leader is not heard (rebase)
        now = core.telemetry()
        assert all(np.allclose(now[k], before[k], rtol=0, atol=1e-12) for k in before if k != "u")


def test_fresh_restart_resets_the_observers_and_keeps_the_plant(core: AgentCore) -> None:
    if core.id == "leader":
        return
    for sender in core.senders:
        core.on_message(_message(core, sender, 0, 0.0, value=3.0), 0.0)
    for k in range(20):
        core.tick(0.01 * k)
    x = core.state["x"].copy()  # type: ignore[attr-defined]
    core.restart(1.0, resume=False)
    alg = core.algorithm  # type: ignore[attr-defined]
    fresh = alg.initial_state(x, core.state.get("v"), core.params)  # type: ignore[attr-defined]
    assert all(np.array_equal(core.state[k], fresh[k]) for k in fresh)  # type: ignore[attr-defined]


def test_non_finite_estimates_raise_diverged_error_not_value_error(core: AgentCore) -> None:
    core.state = {k: np.full_like(v, np.inf) for k, v in core.state.items()}  # type: ignore[attr-defined]
    with pytest.raises(DivergedError) as info, np.errstate(all="ignore"):
        core.tick(0.0)
    assert not isinstance(info.value, ValueError)
