"""Agent cores: one agent's state machine over the core algebra — messages in, ticks, messages out. No I/O, no clock.

Every core satisfies :class:`AgentCore`. A follower keeps the latest value received from each sender (its
**mailbox**, with the value's stamp and arrival) and, on each tick at simulated time ``now``:

1. advances its state over the time that really elapsed since its last tick, with the inputs of the last
   tick held: explicit Euler with that tick's derivative, or the algorithm's implicit ``discrete_step``
   (``[runtime] discretization``) — the same step as the reference simulator with ``dt`` = tick. A late tick
   is split into sub-steps of at most one period (:mod:`~lftrack.agents.runtime._steps`), counted in
   :class:`CoreStatistics`;
2. evaluates its observations and the neighbour terms ``sum_j a_ij (q_i - q_j)`` from the mailbox
   (a neighbour not heard from yet is left out; the leader term counts once the leader is heard, and when
   it switches on or off the algorithm's ``rebase`` keeps the observations from jumping);
3. computes its derivative and control, and returns the messages for its neighbours.

The leader integrates its own dynamics the same way and sends the algorithm's leader fields to the followers
with ``b_i > 0``.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple, Protocol

import numpy as np

from lftrack.agents.core.algorithm import LEADER_SIGNALS, Algorithm, NeighbourEntry, State
from lftrack.agents.core.discrete import DISCRETIZATIONS, Step
from lftrack.agents.core.leader import LeaderModel
from lftrack.agents.core.params import Params
from lftrack.agents.runtime._steps import substeps
from lftrack.transport.errors import WireError
from lftrack.transport.keys import validate_agent_id, validate_run_id
from lftrack.transport.wire import Message, trusted_message

if TYPE_CHECKING:
    from lftrack.scenarios import Scenario

__all__ = ["AgentCore", "CoreStatistics", "DivergedError", "FollowerCore", "LeaderCore", "MailboxEntry",
           "cores_for"]


class DivergedError(ArithmeticError):
    """An agent's estimates are no longer finite; nothing of it can go on the wire. Not a bad packet, not a bug."""


class CoreStatistics(NamedTuple):
    """What a core did with the messages it was handed (immutable snapshot)."""

    stale: int  # older (by sender stamp, then seq) than what the mailbox held: dropped
    overwritten: int  # mailbox values replaced before any tick used them
    expired: int  # mailbox values dropped for age (runtime.max_age)
    late_steps: int = 0  # sub-steps of late ticks (one split into n sub-steps counts n; see _steps.LATE_AFTER)


class AgentCore(Protocol):
    """The contract between an agent's core and the shell that runs it (checked by tests/runtime)."""

    id: str
    senders: frozenset[str]  # whose messages it takes
    targets: tuple[str, ...]  # whom its ticks send to

    def on_message(self, msg: Message, now: float) -> bool:
        """Offer an envelope-checked message; returns whether it was kept. Raises WireError for wrong fields."""
        ...

    def tick(self, now: float) -> list[Message]:
        """Advance to ``now``; the messages of this tick. Raises :class:`DivergedError`."""
        ...

    def restart(self, now: float, *, resume: bool, down_for: float = 0.0) -> None:
        """Back up after ``down_for`` s down (plant held: ``u = 0``); observers kept (``resume``) or fresh."""
        ...

    def ages(self, now: float) -> dict[str, float]:
        """Age (``now`` − sender's stamp) of the value held from each sender."""
        ...

    def telemetry(self) -> dict[str, np.ndarray]:
        """The recorded signals of the last tick."""
        ...

    def statistics(self) -> CoreStatistics: ...


@dataclass
class MailboxEntry:
    """The latest message from one sender."""

    values: Mapping[str, np.ndarray]
    stamp: float  # sender's simulated time
    seq: int
    received: float  # receiver's simulated time of arrival


@dataclass
class _Outbox:
    """Sequence numbers per destination; ids are validated once here, so messages are built unchecked."""

    run: str
    src: str
    seq: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        validate_run_id(self.run)
        validate_agent_id(self.src)

    def message(self, dst: str, now: float, fields: Mapping[str, np.ndarray]) -> Message:
        n = self.seq.get(dst)
        if n is None:
            validate_agent_id(dst)
            n = 0
        self.seq[dst] = n + 1
        return trusted_message(self.run, self.src, dst, n, now, fields)


class _Held(NamedTuple):
    """What a follower's tick used, held over the step to its next tick (and every sub-step of a late one)."""

    leader: dict[str, np.ndarray]  # x0, u0, v0 in use (zeros while the leader is not heard)
    b: float  # b_i in use: b_i once the leader is heard, else 0
    neighbours: tuple[tuple[float, Mapping[str, np.ndarray]], ...]  # (a_ij, values) of the neighbours heard
    degree: float  # sum of those a_ij: d nbr[q] / d q_i
    view: dict[str, NeighbourEntry] | None  # for algorithms with neighbour_view


class _Evaluation(NamedTuple):
    obs: State
    nbr: State
    rate: State  # rhs: the explicit derivative
    u: np.ndarray


class FollowerCore:
    """Follower ``agent_id`` running ``algorithm`` with its own ``tau_i``, ``b_i`` and neighbour weights.

    ``period`` is its nominal tick period (simulated s): no step is longer than
    :data:`~lftrack.agents.runtime._steps.LATE_AFTER` periods, a later tick is split into sub-steps of at
    most one period (None: no bound). ``discretization`` is ``"explicit"`` or ``"implicit"``
    (:mod:`lftrack.agents.core.discrete`; explicit Euler for an algorithm without ``discrete_step``).

    The leader values in use change when the leader is first heard, expires (``max_age``) or is heard again
    (after a restart's empty mailbox): the algorithm's ``rebase`` then keeps the observations continuous
    (``u0_hat = z + b l x0`` does not jump by ``b l x0``). The leader values of the first tick (or of the first
    tick after a fresh restart) set the initial condition, as in the reference simulator.
    """

    def __init__(self, run: str, agent_id: str, algorithm: Algorithm, params: Params, b: float,
                 neighbours: Mapping[str, float], x: np.ndarray, v: np.ndarray | None,
                 max_age: float | None = None, *, period: float | None = None,
                 discretization: str = "explicit") -> None:
        if discretization not in DISCRETIZATIONS:
            raise ValueError(f"discretization must be one of {DISCRETIZATIONS}, got {discretization!r}")
        if period is not None and not (math.isfinite(period) and period > 0):
            raise ValueError(f"tick period must be a finite number > 0 (or None), got {period!r}")
        self.id, self.algorithm, self.params, self.b = agent_id, algorithm, params, float(b)
        self.max_age = max_age  # opt-in: a value older than this counts as not heard (a dead neighbour)
        self.period, self.discretization = period, discretization
        self._implicit = discretization == "implicit"
        self.neighbours = dict(neighbours)
        self.targets = tuple(self.neighbours)
        self.senders = frozenset(self.neighbours) | ({"leader"} if self.b > 0 else frozenset())
        self.state: State = algorithm.initial_state(x, v, params)
        self.mailbox: dict[str, MailboxEntry] = {}
        self._stale = self._overwritten = self._expired = self._late = 0
        self._unused: set[str] = set()
        self._outbox = _Outbox(run, agent_id)
        self._last_tick: float | None = None
        self._held: _Held | None = None  # None: nothing to step with (first tick, just restarted)
        self._eval: _Evaluation | None = None
        self._in_use: tuple[dict[str, np.ndarray], float] | None = None  # leader values of the last tick
        self.last: dict[str, np.ndarray] = {}  # observations and u of the last tick (telemetry)

    def on_message(self, msg: Message, now: float) -> bool:
        """Keep ``msg`` if it is newer than what the mailbox holds from its sender. Returns whether kept.

        Newer means a later sender time stamp (sequence number breaks ties): reordered and duplicated
        copies are dropped, while a sender that restarted (sequence numbers from 0 again, on the run's
        shared clock) is heard at once.
        """
        self._check_fields(msg)
        old = self.mailbox.get(msg.src)
        if old is not None and (msg.stamp, msg.seq) <= (old.stamp, old.seq):
            self._stale += 1
            return False
        if old is not None and msg.src in self._unused:
            self._overwritten += 1
        self.mailbox[msg.src] = MailboxEntry(msg.fields, msg.stamp, msg.seq, now)
        self._unused.add(msg.src)
        return True

    def _check_fields(self, msg: Message) -> None:
        """A well-formed message can still carry the wrong estimates for this algorithm: refuse it."""
        expected = self.algorithm.leader_fields if msg.src == "leader" else self.algorithm.shared
        missing = [q for q in expected if q not in msg.fields]
        if missing:
            raise WireError("missing", f"{msg.src} sent {sorted(msg.fields)}; {self.algorithm.name} needs {missing}")
        if msg.dim != self.state["x"].shape[0]:
            raise WireError("dim", f"{msg.src} sent dim {msg.dim}, this run has dim {self.state['x'].shape[0]}")

    def restart(self, now: float, *, resume: bool, down_for: float = 0.0) -> None:
        """Back up: the plant held still while down (``x`` moved on with ``v``); empty mailbox."""
        state = {k: v.copy() for k, v in self.state.items()}
        if "v" in state:
            state["x"] = state["x"] + down_for * state["v"]
        if not resume:
            state = self.algorithm.initial_state(state["x"], state.get("v"), self.params)
            self._in_use = None  # fresh observers: the next tick sets their initial condition
        self.state = state
        self.mailbox.clear()
        self._unused.clear()
        self._last_tick, self._held, self._eval = now, None, None

    def tick(self, now: float) -> list[Message]:
        """Advance to ``now`` and return this tick's messages to the neighbours."""
        if self._held is not None and self._eval is not None and self._last_tick is not None:
            self._advance(now - self._last_tick, self._held, self._eval)
        self._last_tick = now
        if self.max_age is not None:
            self._expire(now)
        if self.algorithm.refresh is not None:  # a discrete update from the per-sender view (held values)
            self.state = {**self.state, **self.algorithm.refresh(self.state, self.view(now), now, self.params)}
        held = self._inputs(now)
        self._keep_continuous(held)
        ev = self._evaluate(self.state, held)
        if not math.isfinite(ev.u.sum()):  # u is built from every estimate: one check covers them all
            raise DivergedError(f"{self.id}: non-finite estimates at t = {now:g}: the run diverged")
        self._held, self._eval = held, ev
        self._unused.clear()
        self.last = {**ev.obs, "u": ev.u}
        shared = {q: ev.obs[q] for q in self.algorithm.shared}
        return [self._outbox.message(j, now, shared) for j in self.targets]

    def _advance(self, elapsed: float, held: _Held, ev: _Evaluation) -> None:
        """Step over ``elapsed`` s with the last tick's inputs held, in sub-steps if the tick is late."""
        alg, p = self.algorithm, self.params
        n, h = substeps(elapsed, self.period)
        if n > 1:
            self._late += n
        step, state = Step(h, held.degree), self.state
        for j in range(n):
            if j:  # the later sub-steps of a late tick: re-evaluated at the new state, inputs held
                ev = self._evaluate(state, held)
            state = alg.advance(state, ev.obs, ev.nbr, held.leader, held.b, p, step, ds=ev.rate,
                                implicit=self._implicit)
        self.state = state

    def _inputs(self, now: float) -> _Held:
        """The leader values and neighbour values this tick uses (a sender not heard is left out)."""
        zero = np.zeros_like(self.state["x"])
        leader_msg = self.mailbox.get("leader") if self.b > 0 else None
        if leader_msg is not None:
            leader, b = {q: leader_msg.values.get(q, zero) for q in LEADER_SIGNALS}, self.b
        else:
            leader, b = dict.fromkeys(LEADER_SIGNALS, zero), 0.0
        heard = tuple((a_ij, entry.values) for j, a_ij in self.neighbours.items()
                      if (entry := self.mailbox.get(j)) is not None)
        view = self.view(now) if self.algorithm.neighbour_view else None
        return _Held(leader, b, heard, float(sum(a for a, _ in heard)), view)

    def _keep_continuous(self, held: _Held) -> None:
        """When the leader values in use switch on or off, let the algorithm keep its observations continuous."""
        if self._in_use is not None and self._in_use[1] != held.b and self.algorithm.rebase is not None:
            self.state = self.algorithm.rebase(self.state, self._in_use[0], self._in_use[1], held.leader, held.b,
                                               self.params)
        self._in_use = (held.leader, held.b)

    def _evaluate(self, state: State, held: _Held) -> _Evaluation:
        alg, p = self.algorithm, self.params
        obs = alg.observe(state, held.leader, held.b, p)
        nbr = {q: np.zeros_like(state["x"]) for q in alg.shared}
        for a_ij, values in held.neighbours:
            for q in alg.shared:
                nbr[q] += a_ij * (obs[q] - values[q])
        if alg.neighbour_view:
            rate, u = alg.rhs(state, obs, nbr, held.leader, held.b, p, view=held.view)
        else:
            rate, u = alg.rhs(state, obs, nbr, held.leader, held.b, p)
        return _Evaluation(obs, nbr, rate, u)

    def view(self, now: float) -> dict[str, NeighbourEntry]:
        """The per-sender view of the mailbox (values, stamps, ages, weights)."""
        weight = {**self.neighbours, "leader": self.b}
        return {j: NeighbourEntry(e.values, e.stamp, now - e.stamp, weight[j]) for j, e in self.mailbox.items()}

    def _expire(self, now: float) -> None:
        for j in [j for j, e in self.mailbox.items() if now - e.stamp > self.max_age]:  # type: ignore[operator]
            del self.mailbox[j]
            self._expired += 1

    def ages(self, now: float) -> dict[str, float]:
        return {j: now - e.stamp for j, e in self.mailbox.items()}

    def telemetry(self) -> dict[str, np.ndarray]:
        """What the last tick saw and did: the algorithm's recorded signals (observations over states)."""
        last, state = self.last, self.state
        return {k: last[k] if k in last else state[k] for k in self.algorithm.recorded if k in last or k in state}

    def statistics(self) -> CoreStatistics:
        return CoreStatistics(self._stale, self._overwritten, self._expired, self._late)


class LeaderCore:
    """The leader: its dynamics and input profile; sends ``fields`` to the followers it talks to.

    Like a follower it never takes a step longer than ``LATE_AFTER`` periods: a late tick is split into
    sub-steps, each driven by the input profile at its own start.
    """

    senders: frozenset[str] = frozenset()  # nobody talks to the leader

    def __init__(self, run: str, model: LeaderModel, fields: tuple[str, ...], followers: Mapping[str, float],
                 *, period: float | None = None) -> None:
        self.id, self.model, self.fields, self.period = "leader", model, fields, period
        self.targets = tuple(f for f, b in followers.items() if b > 0)
        self.state: State = model.initial_state()
        self._outbox = _Outbox(run, "leader")
        self._last_tick: float | None = None
        self._rate: State | None = None
        self._late = 0
        self.last: dict[str, np.ndarray] = {}

    def on_message(self, msg: Message, now: float) -> bool:
        return False  # the envelope check already refuses every sender (senders is empty)

    def tick(self, now: float) -> list[Message]:
        self.step(now)
        values = {q: self.last[q] for q in self.fields}
        return [self._outbox.message(f, now, values) for f in self.targets]

    def step(self, now: float) -> dict[str, np.ndarray]:
        """The tick without its messages: the plant moved to ``now``, and what it shows there (:attr:`last`)."""
        if self._rate is not None and self._last_tick is not None:
            self._advance(now - self._last_tick, self._last_tick, self._rate)
        self._last_tick = now
        u0 = self.model.u0(now)
        self._rate = self.model.rhs(self.state, u0)
        self.last = self.model.view(self.state, u0, self.model.u0_rate(now) if "du0" in self.fields else None)
        if not math.isfinite(sum(float(v.sum()) for v in self.last.values())):
            raise DivergedError(f"leader: non-finite state at t = {now:g}")
        return self.last

    def _advance(self, elapsed: float, start: float, rate: State) -> None:
        n, h = substeps(elapsed, self.period)
        if n > 1:
            self._late += n
        state = self.state
        for j in range(n):
            if j:
                rate = self.model.rhs(state, self.model.u0(start + j * h))
            state = {k: v + h * rate[k] for k, v in state.items()}
        self.state = state

    def restart(self, now: float, *, resume: bool, down_for: float = 0.0) -> None:
        """The leader has no observers: it always resumes, its plant having moved on with ``v0``."""
        if self.model.order == 2:
            self.state = {**self.state, "x": self.state["x"] + down_for * self.state["v"]}
        self._last_tick, self._rate = now, None

    def ages(self, now: float) -> dict[str, float]:
        return {}

    def telemetry(self) -> dict[str, np.ndarray]:
        return {"x0": self.last["x0"], "v0": self.last["v0"], "u0": self.last["u0"]}

    def statistics(self) -> CoreStatistics:
        return CoreStatistics(0, 0, 0, self._late)


def cores_for(scenario: Scenario, run: str,
              only: Collection[str] | None = None) -> dict[str, FollowerCore | LeaderCore]:
    """One core per agent of ``scenario``: ``{"leader": LeaderCore, "f1": FollowerCore, ...}``; with ``only``, the
    cores of those agents (an agent process builds its own, not the whole run's)."""
    g, alg = scenario.graph, scenario.algorithm
    ids = g.ids
    rt = scenario.runtime
    cores: dict[str, FollowerCore | LeaderCore] = {}
    if only is None or "leader" in only:
        cores["leader"] = LeaderCore(run, scenario.leader, alg.leader_fields, dict(zip(ids, g.b, strict=True)),
                                     period=1.0 / rt.rate_of("leader"))
    for i, fid in enumerate(ids):
        if only is not None and fid not in only:
            continue
        nbrs = {ids[j]: w for j, w in g.neighbours(i).items()}
        v = None if scenario.v_init is None else scenario.v_init[i]
        cores[fid] = FollowerCore(run, fid, alg, scenario.params.for_follower(i), g.b[i], nbrs,
                                  scenario.x_init[i], v, rt.max_age, period=1.0 / rt.rate_of(fid),
                                  discretization=rt.discretization)
    return cores
