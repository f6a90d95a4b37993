"""``lftrack agent``: one agent as its own process over Zenoh (launched locally, in a container, or by hand).

The agent opens its session, subscribes to its inbox and to the run's control key, declares its
liveliness token, then waits for a coordinator's start message (``t0``, the shared start time) unless
``t0`` is given; a start message that does not decode (:func:`lftrack.transport.wire.decode_start`) is
counted by reason, logged at most every :data:`START_LOG_INTERVAL_S` and ignored. It stops at the end of
the run, on SIGINT/SIGTERM, or when the coordinator that started it has been gone for
:data:`ORPHAN_GRACE_S` (a partition shorter than that is ridden out); its session is always closed.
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
from lftrack.agents.runtime.loop import SystemClock, TickPlan, run_agent
from lftrack.agents.runtime.shell import AgentShell, RejectLog
from lftrack.agents.runtime.telemetry import TelemetryWriter
from lftrack.scenarios import Scenario
from lftrack.transport import keys
from lftrack.transport.errors import WireError
from lftrack.transport.faults import FaultyTransport, fault_seed
from lftrack.transport.keys import control_key, coordinator_key
from lftrack.transport.wire import StartMessage, decode_start

__all__ = ["AgentOptions", "StartListener", "StartTimeout", "agent_main", "check_agent_ids", "serve_agent"]

_log = logging.getLogger("lftrack.agent")


EXIT_STOPPED_EARLY = 3  # SIGINT/SIGTERM or a lost coordinator ended the agent before the run's end
EXIT_DIVERGED = 4  # the agent's estimates became non-finite (an event in its telemetry says when)
ORPHAN_GRACE_S = 30.0  # wall seconds an agent keeps running after its coordinator disappeared
START_LOG_INTERVAL_S = 5.0  # wall seconds between two log lines about invalid start messages


class StartTimeout(RuntimeError):
    """No coordinator sent the start message in time."""


class StartListener:
    """The handler of the control key: the first valid start message resolves ``started``.

    Anything else on the key is counted in :attr:`rejected` (by :class:`~lftrack.transport.errors.WireError`
    reason), logged at most once per ``interval`` wall seconds with the count since, and ignored: a bad
    packet never stops an agent. ``wall`` (epoch s) bounds ``t0`` (:func:`~lftrack.transport.wire.decode_start`).
    """

    def __init__(self, agent: str, started: asyncio.Future[StartMessage], *, interval: float = START_LOG_INTERVAL_S,
                 wall: Callable[[], float] = time.time, monotonic: Callable[[], float] = time.monotonic) -> None:
        self.agent, self.started, self.interval = agent, started, interval
        self.rejected: Counter[str] = Counter()
        self._wall, self._monotonic = wall, monotonic
        self._logged, self._since = -math.inf, 0

    def __call__(self, key: str, payload: bytes) -> None:
        try:
            start = decode_start(payload, now=self._wall())
        except WireError as exc:
            self.rejected[exc.reason] += 1
            self._since += 1
            now = self._monotonic()
            if now - self._logged >= self.interval:
                _log.warning("%s: ignored %d invalid start message(s) on %s: %s", self.agent, self._since, key, exc)
                self._logged, self._since = now, 0
            return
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


def check_agent_ids(scenario: Scenario, agent_ids: list[str]) -> None:
    """``ValueError`` naming the ids that are not agents of ``scenario``."""
    unknown = [a for a in agent_ids if a not in scenario.agent_ids]
    if unknown:
        raise ValueError(f"agent id(s) {unknown} not in scenario {scenario.name}: {scenario.agent_ids}")


async def agent_main(scenario: Scenario, opts: AgentOptions, zenoh_options: Any) -> int:
    """Run one agent to the end in its own Zenoh session; returns a process exit code."""
    from lftrack.transport.zenoh_link import ZenohTransport

    check_agent_ids(scenario, [opts.agent_id])
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    transport = ZenohTransport.open(zenoh_options, loop)
    try:
        return await serve_agent(scenario, opts, transport, stop)
    finally:
        transport.close()


async def serve_agent(scenario: Scenario, opts: AgentOptions, transport: Any, stop: asyncio.Event) -> int:
    """One agent over an open ``transport`` (its own session, or its share of a host's): announce itself, wait
    for the start, run to the end, ``stop`` or divergence. Returns its exit code; the caller closes ``transport``."""
    loop = asyncio.get_running_loop()
    started: asyncio.Future[StartMessage] = loop.create_future()
    on_start = StartListener(opts.agent_id, started)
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
        core = cores_for(scenario, opts.run, only={opts.agent_id})[opts.agent_id]
        with TelemetryWriter(opts.out / f"{opts.agent_id}.telemetry") as telemetry:
            telemetry.write({"k": "event", "t": 0.0, "what": "start", "agent": opts.agent_id, "run": opts.run,
                             **start})
            link: Any = transport
            if not faults.is_none:  # the scenario's [network] faults, on this agent's outgoing links
                if faults.crashes_of(opts.agent_id):
                    _log.warning("%s: [[network.crash]] applies to virtual runs; crash real agents with "
                                 "docker kill or the netns harness", opts.agent_id)
                link = FaultyTransport(
                    transport, faults, loop, lambda: plan.sim_time(time.time()), fault_seed(opts.seed, faults),
                    events=lambda e: telemetry.write({"k": "event", "what": "fault", **e}), time_scale=1 / plan.speed)
            shell = AgentShell(core, run=opts.run, record=telemetry.write,
                               reject_log=RejectLog(opts.agent_id, time.monotonic), record_inputs=True)
            await run_agent(shell, link, plan, telemetry=telemetry, clock=SystemClock(), stop=stop)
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
