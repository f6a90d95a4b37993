"""``lftrack host``: many agents in one process — one asyncio loop, one Zenoh session, each agent as it is alone.

Every hosted agent is :func:`~lftrack.agents.runtime.process.serve_agent` over its own share of the session
(:meth:`~lftrack.transport.zenoh_link.ZenohTransport.share`): its own inbox subscription, liveliness token,
start listener, faults (:class:`~lftrack.transport.faults.FaultyTransport` on its outgoing links), tick plan and
telemetry file. Keys, payloads and timing are those of an agent process, so its neighbours cannot tell the
difference. The hosted agents' tick grids are spread over a period in up to :data:`SLOTS` phases (agent ``j`` of
``K`` at phase ``(j mod S) / S``, ``S = min(K, SLOTS)``, :attr:`~lftrack.agents.runtime.loop.TickPlan.phase`):
ticking all at the same instant on one loop, the last of them would start ``K`` ticks' work late; sharing a phase,
the agents of a slot tick one after the other in one wake-up of the host's one timer
(:class:`~lftrack.agents.runtime.loop.Ticker`; without jitter, which gives each tick its own instant), so while the
host keeps up the last of them starts about a slot's share of the host's work late (``1 / S`` of a period at full
load).
An agent that ends (the run's end, divergence) undeclares its token and subscriptions as a process that exits would.
Hosted neighbours talk through their one session: an estimate for a subscription of the same session is handed to
it without a zenoh ``put``, and goes on the wire too while a subscriber in another session matches its key
(``ZenohTransport.publish``; ``tests/transport/test_zenoh_link.py``).

The launcher groups agents per process (:func:`host_groups`: neighbours together where it can, so that few messages
cross between hosts) and connects the hosts' sessions along the graph (:func:`group_mesh`); ``lftrack compose
--agents-per-container`` groups them per container the same way. When the run is one host per usable CPU (what
``auto`` makes of enough agents), each host runs on a CPU of its own (:func:`host_cpus`, ``lftrack host --cpu``):
its loop and its zenoh threads stay on one core's caches instead of following the kernel's moves between cores.
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import signal
from collections.abc import Collection, Mapping, Sequence
from contextlib import suppress
from dataclasses import replace
from pathlib import Path
from typing import Any

from lftrack.agents.runtime.grouping import Traffic, grouped
from lftrack.agents.runtime.loop import Ticker
from lftrack.agents.runtime.process import (
    EXIT_STOPPED_EARLY,
    AgentOptions,
    _signal_reason,
    check_agent_ids,
    exit_with_launcher,
    serve_agent,
)
from lftrack.scenarios import Scenario

__all__ = ["ALONE_UP_TO", "SLOTS", "group_mesh", "groups_of", "host_cpus", "host_groups", "host_main",
           "link_group_logs", "per_agent", "pin_to_cpu", "spread_ticks", "usable_cpus"]

_log = logging.getLogger("lftrack.host")

ALONE_UP_TO = 16  # "auto": up to this many agents each keeps its own process (as before hosts; 21 held 100%)
SLOTS = 16  # tick phases of a host: beyond this many agents, agents share them (a slot every 1.25 ms at 50 Hz)


def groups_of(agent_ids: Sequence[str], per_process: int) -> list[list[str]]:
    """``agent_ids`` in scenario order, ``per_process`` to a group (the last may be smaller)."""
    if isinstance(per_process, bool) or not isinstance(per_process, int) or per_process < 1:
        raise ValueError(f"agents per process must be an integer >= 1, got {per_process!r}")
    ids = list(agent_ids)
    return [ids[k:k + per_process] for k in range(0, len(ids), per_process)]


def host_groups(agent_ids: Sequence[str], per_process: int | str = 1, *, cores: int | None = None,
                links: Traffic | None = None) -> list[list[str]]:
    """The processes of a run: groups of ``per_process`` agents (:func:`groups_of`'s sizes); ``"auto"``: one
    process per agent up to :data:`ALONE_UP_TO` agents, else one process per core (``cores``, default
    :func:`usable_cpus`). With ``links`` (:func:`~lftrack.agents.runtime.grouping.traffic`), the agents of a group
    are chosen along the graph (:func:`~lftrack.agents.runtime.grouping.grouped`), else in scenario order."""
    if per_process == "auto":
        n, cores = len(agent_ids), cores or len(usable_cpus()) or 1
        per_process = 1 if n <= ALONE_UP_TO else math.ceil(n / cores)
    if isinstance(per_process, str):
        raise ValueError(f"agents per process must be an integer >= 1 or 'auto', got {per_process!r}")
    groups = groups_of(agent_ids, per_process)
    if links is None or len(groups) == 1 or per_process == 1:
        return groups
    return grouped(agent_ids, [len(g) for g in groups], links)


def usable_cpus() -> list[int]:
    """The CPUs this process may run on (its affinity: a container's or ``taskset``'s set), in order."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def host_cpus(groups: Sequence[Sequence[str]], allowed: Collection[int] | None = None) -> list[int]:
    """The CPU of each process of ``groups``, in order: one of ``allowed`` (default :func:`usable_cpus`) each when
    the run is one host of several agents per CPU, at least two of them; otherwise none (``[]``: the kernel places
    them, as it may spread a host's threads over idle cores)."""
    cpus = sorted(allowed) if allowed is not None else usable_cpus()
    if len(groups) < 2 or len(groups) != len(cpus) or any(len(g) < 2 for g in groups):
        return []
    return cpus


def pin_to_cpu(cpu: int) -> bool:
    """Run this process (every thread it has, and those it starts from now on) on ``cpu`` only. ``ValueError`` for a
    CPU it may not use; False (logged) if the kernel refuses all the same (a container forbidding it, a CPU just
    gone offline): the host then runs where the kernel puts it."""
    if isinstance(cpu, bool) or not isinstance(cpu, int) or cpu < 0:
        raise ValueError(f"--cpu must be an integer >= 0, got {cpu!r}")
    if not hasattr(os, "sched_setaffinity"):
        raise ValueError("--cpu needs Linux (os.sched_setaffinity)")
    allowed = usable_cpus()
    if cpu not in allowed:
        raise ValueError(f"--cpu {cpu}: this process may run on CPUs {_ranges(allowed)} only")
    try:
        for tid in sorted(int(t) for t in os.listdir("/proc/self/task")):  # numpy's BLAS threads are up already
            with suppress(ProcessLookupError):  # a thread that ended meanwhile
                os.sched_setaffinity(tid, {cpu})
    except OSError as exc:
        _log.warning("cannot keep this host on CPU %d (%s); the kernel places it", cpu, exc.strerror or exc)
        return False
    return True


def _ranges(cpus: Sequence[int]) -> str:
    """``0-3,8,10-11``."""
    runs: list[list[int]] = []
    for c in cpus:
        if runs and c == runs[-1][1] + 1:
            runs[-1][1] = c
        else:
            runs.append([c, c])
    return ",".join(f"{a}-{b}" if b > a else str(a) for a, b in runs)


def spread_ticks(agents: Sequence[AgentOptions], slots: int = SLOTS) -> list[AgentOptions]:
    """The hosted ``agents`` with their tick grids spread over a period: agent ``j`` of ``K`` at phase ``(j mod S)
    / S`` with ``S = min(K, slots)`` (``j / K`` up to ``slots`` agents)."""
    if isinstance(slots, bool) or not isinstance(slots, int) or slots < 1:
        raise ValueError(f"tick slots must be an integer >= 1, got {slots!r}")
    s = min(len(agents), slots)
    return [replace(o, phase=(j % s) / s) for j, o in enumerate(agents)]


def per_agent(codes: Mapping[str, int | None], groups: Sequence[Sequence[str]]) -> dict[str, int | None]:
    """Exit codes per process (named by its group's first agent) as exit codes per agent."""
    return {a: codes[g[0]] for g in groups for a in g}


def link_group_logs(logs: Path, group: Sequence[str]) -> None:
    """``logs/<agent>.log`` for every agent of a hosted ``group``: a link to the host's log, ``<first>.log``."""
    for agent in group[1:]:
        link = logs / f"{agent}.log"
        link.unlink(missing_ok=True)
        link.symlink_to(f"{group[0]}.log")


def group_mesh(scenario: Scenario, groups: Sequence[Sequence[str]],
               endpoints: Mapping[str, str]) -> dict[str, list[str]]:
    """Who connects to whom when agents share sessions: group ``g`` (named by its first agent, with endpoint
    ``endpoints[g]``) dials each later group holding a neighbour of one of its agents — one link per pair of
    sessions, as :func:`~lftrack.agents.runtime.launch.mesh` gives one per pair of agents."""
    from lftrack.agents.runtime.launch import mesh

    names = [g[0] for g in groups]
    where = {a: k for k, g in enumerate(groups) for a in g}
    if sorted(where) != sorted(scenario.agent_ids) or sum(map(len, groups)) != len(where):
        raise ValueError(f"groups {groups} must hold every agent of {scenario.name} exactly once")
    linked: dict[int, set[int]] = {k: set() for k in range(len(groups))}
    for a, dials in mesh(scenario, {a: a for a in scenario.agent_ids}).items():  # the agents each agent dials
        for b in dials:
            i, j = sorted((where[a], where[b]))
            if i != j:
                linked[i].add(j)
    return {names[i]: [endpoints[names[j]] for j in sorted(js)] for i, js in linked.items()}


async def host_main(scenario: Scenario, agents: Sequence[AgentOptions], zenoh_options: Any, *,
                    cpu: int | None = None) -> int:
    """Run ``agents`` (one :class:`AgentOptions` each) on one session until every one ended; returns the
    process exit code: 0 if all ended well, else the largest of their codes. An agent that raised (no start
    message, say) is logged; the first such error is raised once every agent has ended. ``cpu``: run on that CPU
    only (:func:`pin_to_cpu`, before zenoh starts its threads)."""
    from lftrack.transport.zenoh_link import ZenohTransport

    check_agent_ids(scenario, [o.agent_id for o in agents])
    if len({o.agent_id for o in agents}) != len(agents):
        raise ValueError(f"an agent is hosted twice: {[o.agent_id for o in agents]}")
    if cpu is not None and pin_to_cpu(cpu):
        _log.info("hosted %d agents on CPU %d", len(agents), cpu)
    agents = spread_ticks(agents)
    loop = asyncio.get_running_loop()
    stops = [asyncio.Event() for _ in agents]
    why: list[str] = []  # what stopped the agents early (a signal, the launcher gone), for their events

    def stop_all(sig: int) -> None:
        why.append(_signal_reason(sig))
        for stop in stops:
            stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop_all, sig)
    if exit_with_launcher() is False:
        _log.error("hosted %s: the launcher is gone; not starting", [o.agent_id for o in agents])
        return EXIT_STOPPED_EARLY
    session = ZenohTransport.open(zenoh_options, loop)
    ticker = Ticker()
    try:
        async def one(opts: AgentOptions, stop: asyncio.Event) -> int:
            transport = session.share()
            try:
                return await serve_agent(scenario, opts, transport, stop, why=why, ticker=ticker)
            finally:
                transport.close()

        results = await asyncio.gather(*(one(o, s) for o, s in zip(agents, stops, strict=True)),
                                       return_exceptions=True)
    finally:
        session.close()
    errors = [(o.agent_id, r) for o, r in zip(agents, results, strict=True) if isinstance(r, BaseException)]
    for agent, exc in errors:
        _log.error("%s: %s: %s", agent, type(exc).__name__, exc)
    if errors:
        raise errors[0][1]
    codes = [int(r) for r in results if not isinstance(r, BaseException)]
    return max(codes, default=0)
