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

Started by ``lftrack run`` (:data:`LAUNCHER_PID_ENV` set), an agent also stops when its launcher dies, however:
:func:`exit_with_launcher` asks Linux for SIGTERM on the death of its parent (``PR_SET_PDEATHSIG``). In a
container or under a supervisor the variable is unset and the coordinator rule above applies.

Its telemetry file is also streamed over Zenoh and served on a queryable
(:mod:`~lftrack.agents.runtime.telemetry_stream`); with ``linger`` the agent keeps serving it after the end
until the collector releases it, so a collector on another machine needs no shared disk.
"""

from __future__ import annotations

import asyncio
import ctypes
import logging
import math
import os
import signal
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

from lftrack.agents.runtime.agent import cores_for
from lftrack.agents.runtime.guard import guard_for
from lftrack.agents.runtime.loop import SystemClock, Ticker, TickPlan, run_agent
from lftrack.agents.runtime.shell import AgentShell, RejectLog
from lftrack.agents.runtime.telemetry import TelemetryWriter
from lftrack.agents.runtime.telemetry_stream import ChunkPublisher, file_server
from lftrack.scenarios import Scenario
from lftrack.transport import keys
from lftrack.transport.errors import WireError
from lftrack.transport.faults import FaultyTransport, fault_seed
from lftrack.transport.keys import control_key, coordinator_key
from lftrack.transport.wire import StartMessage, decode_start

__all__ = ["LAUNCHER_PID_ENV", "START_TOKEN_ENV", "AgentOptions", "StartListener", "StartPolicy", "StartTimeout",
           "agent_main", "check_agent_ids", "exit_with_launcher", "serve_agent"]

_log = logging.getLogger("lftrack.agent")


EXIT_STOPPED_EARLY = 3  # SIGINT/SIGTERM or a lost coordinator ended the agent before the run's end
EXIT_DIVERGED = 4  # the agent's estimates became non-finite (an event in its telemetry says when)
EXIT_IO = 5  # its telemetry could not be written (disk full, folder unwritable)
ORPHAN_GRACE_S = 30.0  # wall seconds an agent keeps running after its coordinator disappeared
START_LOG_INTERVAL_S = 5.0  # wall seconds between two log lines about invalid start messages
LAUNCHER_PID_ENV = "LFTRACK_LAUNCHER_PID"  # set by lftrack run: the pid of the launcher, the agent's parent
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def exit_with_launcher(environ: dict[str, str] | None = None) -> bool | None:
    """Have the kernel send SIGTERM to this process when its launcher (:data:`LAUNCHER_PID_ENV`) dies.

    Returns ``None`` when not started by a launcher (or not on Linux), ``True`` once armed, ``False`` when the
    launcher is gone already (the caller should stop). The signal follows the parent: when the launcher
    started us through a wrapper process, the wrapper's death is the one that counts; and Linux sends it when
    the parent's *thread* that spawned us ends, so a launcher spawns agents from a thread that lives as long
    as the run (``lftrack run``: the main thread).
    """
    value = (os.environ if environ is None else environ).get(LAUNCHER_PID_ENV)
    if not value or not sys.platform.startswith("linux"):
        return None
    try:
        launcher = int(value)
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0) != 0:
            _log.warning("prctl(PR_SET_PDEATHSIG) failed (errno %d): this agent may outlive its launcher",
                         ctypes.get_errno())
            return None
    except (ValueError, OSError, AttributeError) as exc:
        _log.warning("cannot watch the launcher (%s=%r): %s", LAUNCHER_PID_ENV, value, exc)
        return None
    if os.getppid() == launcher:
        return True
    try:  # re-parented before prctl took effect, or started through a wrapper
        os.kill(launcher, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    return True


def _launcher_gone() -> bool:
    """Did the launcher that started this agent die? (Re-parented away from it, or it is a zombie, or gone.)"""
    value = os.environ.get(LAUNCHER_PID_ENV, "")
    if not value.isdigit():
        return False
    if os.getppid() != int(value):
        return True
    try:  # its threads may still be exiting: the parent-death signal comes when the thread that forked us ends
        with open(f"/proc/{value}/stat", encoding="ascii", errors="replace") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except (OSError, IndexError):
        return True


def _signal_reason(sig: int) -> str:
    """``launcher gone`` when the launcher that started this agent died (the parent-death signal), else the name."""
    return "launcher gone" if _launcher_gone() else signal.Signals(sig).name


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
    linger: float = 0.0  # wall s to keep serving the telemetry file after the end, unless the collector releases
    start_token: bytes | None = None  # the run's start token (LFTRACK_START_TOKEN): only starts signed with it
    phase: float = 0.0  # tick grid shift, a fraction of a period (a host spreads its agents' ticks over the period)


async def _linger(transport: Any, opts: AgentOptions, stop: asyncio.Event) -> None:
    """After the end: keep the session (and the telemetry queryable) up until the collector's release."""
    released = asyncio.Event()
    transport.subscribe(keys.release_key(opts.run), lambda key, payload: released.set())
    _log.info("%s: run over; serving telemetry for up to %g s (until the collector releases it)", opts.agent_id,
              opts.linger)
    waiters = {asyncio.ensure_future(released.wait()), asyncio.ensure_future(stop.wait())}
    _, pending = await asyncio.wait(waiters, timeout=opts.linger, return_when=asyncio.FIRST_COMPLETED)
    for task in pending:
        task.cancel()


def check_agent_ids(scenario: Scenario, agent_ids: list[str]) -> None:
    """``ValueError`` naming the ids that are not agents of ``scenario``."""
    unknown = [x for x in agent_ids if x not in scenario.agent_ids]
    if unknown:
        raise ValueError(f"agent id(s) {unknown} not in scenario {scenario.name}: {scenario.agent_ids}")


async def agent_main(scenario: Scenario, opts: AgentOptions, zenoh_options: Any) -> int:
    """Run one agent to the end in its own Zenoh session; returns a process exit code."""
    from lftrack.transport.zenoh_link import ZenohTransport

    check_agent_ids(scenario, [opts.agent_id])
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    why: list[str] = []  # what stopped the agent early, for its "stopped early" event
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, lambda sig=sig: (why.append(_signal_reason(sig)), stop.set()))
    if exit_with_launcher() is False:
        _log.error("%s: the launcher (pid %s) is gone; not starting", opts.agent_id, os.environ[LAUNCHER_PID_ENV])
        return EXIT_STOPPED_EARLY
    transport = ZenohTransport.open(zenoh_options, loop)
    try:
        return await serve_agent(scenario, opts, transport, stop, why=why)
    finally:
        transport.close()


async def serve_agent(scenario: Scenario, opts: AgentOptions, transport: Any, stop: asyncio.Event, *,
                      why: list[str] | None = None, ticker: Ticker | None = None) -> int:
    """One agent over an open ``transport`` (its own session, or its share of a host's): announce itself, wait
    for the start, run to the end, ``stop`` or divergence. Returns its exit code; the caller closes ``transport``.
    ``why`` collects what stopped it early (shared with whoever sets ``stop``); ``ticker``: the host's timer,
    shared by its agents (:class:`~lftrack.agents.runtime.loop.Ticker`; else the agent sleeps until its slots)."""
    loop = asyncio.get_running_loop()
    why = [] if why is None else why

    def stop_for(reason: str) -> None:
        why.append(reason)
        stop.set()

    started: asyncio.Future[StartMessage] = loop.create_future()
    policy = StartPolicy(opts.run, opts.start_token, opts.speed, opts.duration)
    on_start = StartListener(opts.agent_id, started, policy=policy)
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
                orphaned.append(loop.call_later(ORPHAN_GRACE_S, stop_for, "coordinator gone"))

        transport.subscribe(control_key(opts.run), on_start)
        transport.watch_tokens(coordinator_key(opts.run), on_coordinator)
        transport.declare_token(keys.alive_key(opts.run, opts.agent_id))
        if opts.t0 is not None:
            start = asdict(StartMessage(opts.t0, opts.duration or scenario.duration,
                                        opts.speed or scenario.runtime.speed))
        else:
            _log.info("%s: waiting for the start message on %s (from lftrack run or lftrack collect)",
                      opts.agent_id, control_key(opts.run))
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
                        seed=opts.seed * 1000 + index, phase=opts.phase)
        data_run = keys.data_run_id(opts.run, start["t0"])  # this start's estimate streams: no earlier run's
        core = cores_for(scenario, data_run, only={opts.agent_id})[opts.agent_id]
        path = opts.out / f"{opts.agent_id}.telemetry"
        chunks = ChunkPublisher(partial(transport.bulk_publish, keys.telemetry_key(opts.run, opts.agent_id)))
        with TelemetryWriter(path, on_flush=chunks) as telemetry:
            transport.serve(keys.files_key(opts.run, opts.agent_id),
                            file_server(path, lambda: telemetry.life_mark))
            telemetry.write({"k": "event", "t": 0.0, "what": "start", "agent": opts.agent_id, **start, "run": opts.run,
                             "data_run": data_run, "signed": opts.start_token is not None,
                             **({"phase": opts.phase} if opts.phase else {})})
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
                               guard=guard_for(scenario, start["duration"]), record_inputs=True)
            try:
                await run_agent(shell, link, plan, telemetry=telemetry, clock=None if ticker else SystemClock(),
                                stop=stop, ticker=ticker)
            finally:
                if on_start.rejected:  # the control plane's refusals, next to the shell's stats
                    telemetry.write({"k": "event", "t": shell.last_t, "what": "control_rejected",
                                     "agent": opts.agent_id, "rejected": dict(on_start.rejected)})
                overflowed = transport.statistics().overflowed
                if overflowed:  # a flood outran this agent: its transport dropped the oldest waiting samples
                    _log.warning("%s: %d received samples dropped, the agent fell behind", opts.agent_id, overflowed)
                    telemetry.write({"k": "event", "t": shell.last_t, "what": "overflowed", "agent": opts.agent_id,
                                     "dropped": overflowed})
            code = 0
            if shell.diverged:
                _log.error("%s: diverged (non-finite estimates); stopped at t = %g", opts.agent_id, shell.last_t)
                code = EXIT_DIVERGED
            elif stop.is_set():
                telemetry.write({"k": "event", "t": plan.sim_time(SystemClock().wall()), "what": "stopped early",
                                 "why": why[0] if why else "stop"})
                _log.warning("%s: stopped early (%s)", opts.agent_id, why[0] if why else "stop")
                code = EXIT_STOPPED_EARLY
        chunks.end(telemetry.offset, telemetry.life_mark)
        if opts.linger > 0 and not stop.is_set():
            await _linger(transport, opts, stop)
        return code
    except OSError as exc:  # its telemetry cannot be written (disk full, folder gone): the launcher reports it
        _log.error("%s: cannot write its telemetry in %s: %s; stopping", opts.agent_id, opts.out, exc.strerror or exc)
        return EXIT_IO
    finally:
        if on_start.rejected:
            _log.warning("%s: ignored %d invalid start message(s) in all, by reason: %s", opts.agent_id,
                         on_start.rejected.total(), dict(on_start.rejected))
