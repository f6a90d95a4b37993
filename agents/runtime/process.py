"""``lftrack agent``: one agent as its own process over Zenoh (launched locally, in a container, or by hand).

The agent opens its session, subscribes to the run's control key, declares its liveliness token, then
waits for a coordinator's start message (``t0``, the shared start time) unless ``t0`` is given. A start
message that does not decode (:func:`lftrack.transport.wire.decode_start`) or that :class:`StartPolicy`
refuses (``unauthorised``: not signed with the run's start token when the agent holds one, other speed or
duration than the agent was told, ``t0`` too far ahead, a run already over, or a second start that differs
from the one taken) is counted by reason, logged at most every :data:`START_LOG_INTERVAL_S` and ignored;
the counts end up in the telemetry (a ``control_rejected`` event). Its estimates then flow under the data
run id of this start (:func:`lftrack.transport.keys.data_run_id`), through the scenario's guard
(:func:`lftrack.agents.runtime.guard.guard_for`). It stops at the end of the run, on SIGINT/SIGTERM, or
when the coordinator that started it has been gone for :data:`ORPHAN_GRACE_S` (a partition shorter than that
is ridden out); its session is always closed.
"""

from __future__ import annotations

import asyncio
import logging
import math
import signal
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from lftrack.agents.runtime.agent import cores_for
from lftrack.agents.runtime.guard import guard_for
from lftrack.agents.runtime.loop import SystemClock, TickPlan, run_agent
from lftrack.agents.runtime.shell import AgentShell, RejectLog
from lftrack.agents.runtime.telemetry import TelemetryWriter
from lftrack.scenarios import Scenario
from lftrack.transport import keys
from lftrack.transport.errors import WireError
from lftrack.transport.faults import FaultyTransport, fault_seed
from lftrack.transport.keys import control_key, coordinator_key
from lftrack.transport.wire import StartMessage, decode_start

__all__ = ["START_TOKEN_ENV", "AgentOptions", "StartListener", "StartPolicy", "StartTimeout", "agent_main"]

_log = logging.getLogger("lftrack.agent")


EXIT_STOPPED_EARLY = 3  # SIGINT/SIGTERM or a lost coordinator ended the agent before the run's end
EXIT_DIVERGED = 4  # the agent's estimates became non-finite (an event in its telemetry says when)
ORPHAN_GRACE_S = 30.0  # wall seconds an agent keeps running after its coordinator disappeared
START_LOG_INTERVAL_S = 5.0  # wall seconds between two log lines about invalid start messages
START_GRACE_S = 10.0  # wall s: how far ahead a start's t0, and how long ago its end, may be (StartPolicy)
START_TOKEN_ENV = "LFTRACK_START_TOKEN"  # the run's start token, for agents and their coordinator


@dataclass(frozen=True)
class StartPolicy:
    """Which valid start messages an agent of ``run`` takes as its coordinator's (the rest: ``unauthorised``).

    With the run's start ``token`` only starts signed with it (:func:`~lftrack.transport.wire.decode_start`);
    without one, anybody on the network can send a start, and the checks below are all there is. The
    ``speed`` and ``duration`` the agent was told (``lftrack run`` tells its agents both) must match; ``t0`` may
    be at most ``lead`` wall seconds ahead (a coordinator hands it out :data:`START_LEAD_S` ahead) and the run
    must not have ended more than ``grace`` seconds ago (a replayed start of an earlier run); once a start was
    taken, a different one is refused (repeats of the same are not counted).
    """

    run: str
    token: bytes | None = None
    speed: float | None = None
    duration: float | None = None
    lead: float = START_GRACE_S
    grace: float = START_GRACE_S

    def problem(self, start: StartMessage, now: float, taken: StartMessage | None) -> str | None:
        """Why ``start``, received at wall time ``now``, is not the coordinator's (``None``: it may be)."""
        if taken is not None:
            return None if start == taken else (f"a second start (t0 = {start.t0:.3f}, duration {start.duration:g}, "
                                                f"speed {start.speed:g}) differs from the one taken "
                                                f"(t0 = {taken.t0:.3f}): two coordinators, or a forged start")
        for name, told in (("speed", self.speed), ("duration", self.duration)):
            if told is not None and not math.isclose(getattr(start, name), told, rel_tol=1e-12):
                return f"{name} {getattr(start, name):g}, this agent was told {told:g}"
        if start.t0 > now + self.lead:
            return f"t0 is {start.t0 - now:.1f} s ahead of this machine's clock (at most {self.lead:g} s)"
        if start.end < now - self.grace:
            return f"the run ended {now - start.end:.1f} s ago (a replay of an earlier run's start?)"
        return None


class StartTimeout(RuntimeError):
    """No coordinator sent the start message in time."""


class StartListener:
    """The handler of the control key: the first valid start message resolves ``started``.

    Anything else on the key is counted in :attr:`rejected` (by :class:`~lftrack.transport.errors.WireError`
    reason), logged at most once per ``interval`` wall seconds with the count since, and ignored: a bad
    packet never stops an agent. ``wall`` (epoch s) bounds ``t0`` (:func:`~lftrack.transport.wire.decode_start`).
    With a ``policy``, only the starts it allows count as valid; without one, every later start is ignored.
    """

    def __init__(self, agent: str, started: asyncio.Future[StartMessage], *, interval: float = START_LOG_INTERVAL_S,
                 wall: Callable[[], float] = time.time, monotonic: Callable[[], float] = time.monotonic,
                 policy: StartPolicy | None = None) -> None:
        self.agent, self.started, self.interval, self.policy = agent, started, interval, policy
        self.rejected: Counter[str] = Counter()
        self.taken: StartMessage | None = None
        self._wall, self._monotonic = wall, monotonic
        self._logged, self._since = -math.inf, 0

    def __call__(self, key: str, payload: bytes) -> None:
        try:
            now, policy = self._wall(), self.policy
            if policy is None:
                start = decode_start(payload, now=now)
            else:
                start = decode_start(payload, now=now, token=policy.token, run=policy.run)
                problem = policy.problem(start, now, self.taken)
                if problem is not None:
                    raise WireError("unauthorised", problem)
        except WireError as exc:
            self.rejected[exc.reason] += 1
            self._since += 1
            now = self._monotonic()
            if now - self._logged >= self.interval:
                _log.warning("%s: ignored %d invalid start message(s) on %s: %s", self.agent, self._since, key[:200],
                             str(exc)[:500])
                self._logged, self._since = now, 0
            return
        if self.taken is None:
            self.taken = start
        if not self.started.done():
            self.started.set_result(start)


@dataclass(frozen=True)
class AgentOptions:
    run: str
    agent_id: str
    out: Path
    t0: float | None = None  # start without a coordinator at this wall time
    speed: float | None = None
    duration: float | None = None
    start_timeout: float = 120.0
    seed: int = 0
    start_token: bytes | None = None  # the run's start token (LFTRACK_START_TOKEN): only starts signed with it


async def agent_main(scenario: Scenario, opts: AgentOptions, zenoh_options: Any) -> int:
    """Run one agent to the end; returns a process exit code."""
    from lftrack.transport.zenoh_link import ZenohTransport

    if opts.agent_id not in scenario.agent_ids:
        raise ValueError(f"agent id {opts.agent_id!r} is not in scenario {scenario.name}: {scenario.agent_ids}")
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    started: asyncio.Future[StartMessage] = loop.create_future()
    policy = StartPolicy(opts.run, opts.start_token, opts.speed, opts.duration)
    on_start = StartListener(opts.agent_id, started, policy=policy)
    transport = ZenohTransport.open(zenoh_options, loop)
    try:
        coordinator_seen = False

        orphaned: list[asyncio.TimerHandle] = []

        def on_coordinator(key: str, alive: bool) -> None:
            # A partition also hides the coordinator: ride it out, and only stop if it stays gone.
            nonlocal coordinator_seen
            coordinator_seen = coordinator_seen or alive
            while orphaned:
                orphaned.pop().cancel()
            if not alive and coordinator_seen and started.done():
                _log.warning("%s: the coordinator is gone; stopping in %g s unless it comes back",
                             opts.agent_id, ORPHAN_GRACE_S)
                orphaned.append(loop.call_later(ORPHAN_GRACE_S, stop.set))

        transport.subscribe(control_key(opts.run), on_start)
        transport.watch_tokens(coordinator_key(opts.run), on_coordinator)
        transport.declare_token(keys.alive_key(opts.run, opts.agent_id))
        if opts.t0 is not None:
            start = asdict(StartMessage(opts.t0, opts.duration or scenario.duration,
                                        opts.speed or scenario.runtime.speed))
        else:
            waiter = asyncio.ensure_future(stop.wait())
            done, _ = await asyncio.wait({started, waiter}, timeout=opts.start_timeout,
                                         return_when=asyncio.FIRST_COMPLETED)
            waiter.cancel()
            if stop.is_set():
                return 130
            if not done:
                raise StartTimeout(f"{opts.agent_id}: no start message on {control_key(opts.run)} within "
                                   f"{opts.start_timeout:g} s; is the coordinator (lftrack run / collect) up?")
            start = asdict(started.result())
        rt = scenario.runtime
        index = scenario.agent_ids.index(opts.agent_id)
        faults = scenario.faults
        plan = TickPlan(t0=start["t0"], rate_hz=rt.rate_of(opts.agent_id), duration=start["duration"],
                        speed=start["speed"], jitter=rt.jitter, offset=faults.clock_offset(opts.agent_id),
                        seed=opts.seed * 1000 + index)
        data_run = keys.data_run_id(opts.run, start["t0"])  # this start's estimate streams: no earlier run's
        core = cores_for(scenario, data_run)[opts.agent_id]
        with TelemetryWriter(opts.out / f"{opts.agent_id}.telemetry") as telemetry:
            telemetry.write({"k": "event", "t": 0.0, "what": "start", "agent": opts.agent_id, **start,
                             "data_run": data_run, "signed": opts.start_token is not None})
            link: Any = transport
            if not faults.is_none:  # the scenario's [network] faults, on this agent's outgoing links
                if faults.crashes_of(opts.agent_id):
                    _log.warning("%s: [[network.crash]] applies to virtual runs; crash real agents with "
                                 "docker kill or the netns harness", opts.agent_id)
                link = FaultyTransport(
                    transport, faults, loop, lambda: plan.sim_time(time.time()), fault_seed(opts.seed, faults),
                    events=lambda e: telemetry.write({"k": "event", "what": "fault", **e}), time_scale=1 / plan.speed)
            shell = AgentShell(core, run=data_run, record=telemetry.write,
                               reject_log=RejectLog(opts.agent_id, time.monotonic),
                               guard=guard_for(scenario, start["duration"]))
            try:
                await run_agent(shell, link, plan, telemetry=telemetry, clock=SystemClock(), stop=stop)
            finally:
                if on_start.rejected:  # the control plane's refusals, next to the shell's stats
                    telemetry.write({"k": "event", "t": shell.last_t, "what": "control_rejected",
                                     "agent": opts.agent_id, "rejected": dict(on_start.rejected)})
                overflowed = transport.statistics().overflowed
                if overflowed:  # a flood outran this agent: its transport dropped the oldest waiting samples
                    _log.warning("%s: %d received samples dropped, the agent fell behind", opts.agent_id, overflowed)
                    telemetry.write({"k": "event", "t": shell.last_t, "what": "overflowed", "agent": opts.agent_id,
                                     "dropped": overflowed})
            if shell.diverged:
                _log.error("%s: diverged (non-finite estimates); stopped at t = %g", opts.agent_id, shell.last_t)
                return EXIT_DIVERGED
            if stop.is_set():
                telemetry.write({"k": "event", "t": plan.sim_time(SystemClock().wall()), "what": "stopped early"})
                return EXIT_STOPPED_EARLY
        return 0
    finally:
        if on_start.rejected:
            _log.warning("%s: ignored %d invalid start message(s) in all, by reason: %s", opts.agent_id,
                         on_start.rejected.total(), dict(on_start.rejected))
        transport.close()
