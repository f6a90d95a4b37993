"""``lftrack run``: every agent as its own OS process over Zenoh on this machine, then the run directory.

The launcher spawns the agents *before* it opens its own Zenoh session (no fork after open), waits
until every agent's liveliness token is present, hands out ``t0``, shows progress, stops the agents
(SIGTERM, then SIGKILL for any that hang), merges their telemetry and writes the run directory.
No router: each agent listens on a free loopback port and connects to its neighbours; the launcher's own session
only dials (it listens nowhere). Every run gets a fresh run id (:func:`~lftrack.transport.keys.new_run_id`)
unless one is given, and a fresh start token, handed to the agents in their environment
(:data:`~lftrack.agents.runtime.process.START_TOKEN_ENV`, not on the command line, which every local user can
read): the agents take no start but the launcher's. A zenoh configuration file and ``--cfg`` entries, if given,
apply to the launcher and to every agent (after the endpoints the launcher sets).

Any one process may die. An agent that dies mid-run is marked (:mod:`lftrack.agents.runtime.deaths`) and the
run directory is written from what every agent flushed, ``degraded`` with the reason. The agents get the
launcher's pid (:data:`~lftrack.agents.runtime.process.LAUNCHER_PID_ENV`) and stop when it dies, even by
SIGKILL (:func:`~lftrack.agents.runtime.process.exit_with_launcher`); its ``running`` status is then read as
``abandoned`` (:func:`lftrack.agents.rundir.read_status`).
"""

from __future__ import annotations

import asyncio
import os
import secrets
import signal
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lftrack.agents.rundir import RunDir, scenario_record
from lftrack.agents.runtime.command import agent_command, agent_scenario_file, host_command, python_command
from lftrack.agents.runtime.coordinator import Coordinator, PresenceTimeout
from lftrack.agents.runtime.deaths import mark_deaths, summary
from lftrack.agents.runtime.grouping import cut, traffic
from lftrack.agents.runtime.host import group_mesh, host_cpus, host_groups, link_group_logs, per_agent
from lftrack.agents.runtime.process import LAUNCHER_PID_ENV, START_TOKEN_ENV
from lftrack.agents.runtime.results import write_distributed_run
from lftrack.agents.runtime.summary import LiveSummary
from lftrack.agents.runtime.telemetry import read_records
from lftrack.scenarios import Scenario
from lftrack.transport import keys

__all__ = ["PresenceTimeout", "interruptible", "launch", "mesh", "run_to_dir"]


def mesh(scenario: Scenario, endpoints: dict[str, str]) -> dict[str, list[str]]:
    """Who connects to whom: each agent dials the neighbours it talks to with a larger index."""
    order = {a: k for k, a in enumerate(scenario.agent_ids)}
    g = scenario.graph
    links: dict[str, set[str]] = {a: set() for a in scenario.agent_ids}
    for i, fid in enumerate(g.ids):
        for j in g.neighbours(i):
            links[fid].add(g.ids[j])
        if g.b[i] > 0:
            links[fid].add("leader")
            links["leader"].add(fid)
    return {a: sorted(endpoints[b] for b in peers if order[b] > order[a]) for a, peers in links.items()}


async def _spawn(source: Path, agent: str | list[str], *, run: str, listen: str, connect: list[str], out: Path,
                 speed: float, duration: float, seed: int = 0, start_token: bytes | None = None,
                 config: str | None = None, cfg: Sequence[str] = (),
                 secure: Path | None = None, cpu: int | None = None) -> asyncio.subprocess.Process:
    """One process: ``lftrack agent`` for an agent, ``lftrack host`` for a list of several (logs/<first>.log);
    ``cpu``: the host's CPU (``--cpu``)."""
    if isinstance(agent, list) and len(agent) == 1:
        agent = agent[0]
    log = open(out / "logs" / f"{agent if isinstance(agent, str) else agent[0]}.log", "wb")  # noqa: SIM115
    command: Any = agent_command if isinstance(agent, str) else host_command
    args = python_command(command(str(source), agent, run=run, out=out / "agents", listen=[listen],
                                  connect=connect, speed=speed, duration=duration, config=config, cfg=cfg,
                                  secure=secure, extra=[*(["--seed", str(seed)] if seed else ()),
                                                        *(["--cpu", str(cpu)] if cpu is not None else ())]))
    env = {k: v for k, v in os.environ.items() if k != START_TOKEN_ENV}
    env[LAUNCHER_PID_ENV] = str(os.getpid())  # the agent stops when this process dies (exit_with_launcher)
    if start_token is not None:
        env[START_TOKEN_ENV] = start_token.decode()
    try:
        return await asyncio.create_subprocess_exec(*args, stdin=asyncio.subprocess.DEVNULL, stdout=log,
                                                    stderr=asyncio.subprocess.STDOUT, start_new_session=True, env=env)
    finally:
        log.close()


async def _stop_all(procs: dict[str, asyncio.subprocess.Process], grace: float,
                    signalled: set[str] | None = None) -> dict[str, int | None]:
    """Wait up to ``grace`` s for a clean exit, then SIGTERM, then SIGKILL. Returns exit codes; the agents that
    had to be signalled are added to ``signalled``."""

    async def settle(agent: str, proc: asyncio.subprocess.Process) -> None:
        try:
            await asyncio.wait_for(proc.wait(), grace)
            return
        except TimeoutError:
            pass
        for sig in (signal.SIGTERM, signal.SIGKILL):
            if proc.returncode is None:
                if signalled is not None:
                    signalled.add(agent)
                proc.send_signal(sig)
                try:
                    await asyncio.wait_for(proc.wait(), 3.0)
                except TimeoutError:
                    continue

    await asyncio.gather(*(settle(a, p) for a, p in procs.items()))
    return {a: p.returncode for a, p in procs.items()}


def new_start_token() -> bytes:
    """A fresh start token: 32 random bytes, URL-safe text (it travels in an environment variable)."""
    return secrets.token_urlsafe(32).encode()


async def launch(scenario: Scenario, out: Path, *, run: str, speed: float, duration: float, seed: int = 0,
                 presence_timeout: float = 60.0, config: str | None = None, cfg: Sequence[str] = (),
                 secure: bool = False, groups: list[list[str]] | None = None) -> dict[str, Any]:
    """Run ``scenario`` as real processes, one per agent or one per group of ``groups`` (named by its first
    agent, see :mod:`~lftrack.agents.runtime.host`); returns what the launcher saw (exit codes per agent,
    presence events).

    ``secure``: a fresh CA and certificates in ``out/secure`` (:mod:`lftrack.agents.secure`), TLS endpoints, mutual
    TLS and the run's access control on every session, the launcher's as the coordinator."""
    from lftrack.transport.zenoh_link import ZenohOptions, ZenohTransport, free_tcp_endpoint

    (out / "logs").mkdir(parents=True, exist_ok=True)
    source = agent_scenario_file(scenario, out / "agents")  # the scenario as it is, also if built in Python
    groups = groups or [[a] for a in scenario.agent_ids]
    endpoints = {g[0]: free_tcp_endpoint() for g in groups}
    certs: Path | None = None
    launcher_cfg = ["listen/endpoints:[]", *cfg]  # the launcher only dials
    if secure:
        from lftrack.agents.secure import COORDINATOR, secure_cfg, tls_endpoint, write_certs

        if any(len(g) > 1 for g in groups):
            raise ValueError("--secure runs one process per agent (each holds only its own key): "
                             "no --agents-per-process with it")
        certs = write_certs(scenario, out / "secure", run=run)
        endpoints = {a: tls_endpoint(e) for a, e in endpoints.items()}
        launcher_cfg += secure_cfg(certs, COORDINATOR, run=run)
    dials = group_mesh(scenario, groups, endpoints)
    cpus = dict(zip((g[0] for g in groups), host_cpus(groups), strict=False))  # {} unless one host per CPU
    token = new_start_token()
    procs: dict[str, asyncio.subprocess.Process] = {}
    try:
        for group in groups:
            procs[group[0]] = await _spawn(source, group, run=run, listen=endpoints[group[0]],
                                           connect=dials[group[0]], out=out, speed=speed, duration=duration,
                                           seed=seed, start_token=token, config=config, cfg=cfg, secure=certs,
                                           cpu=cpus.get(group[0]))
            link_group_logs(out / "logs", group)
        loop = asyncio.get_running_loop()
        options = ZenohOptions(connect=list(endpoints.values()), config_file=config, cfg=launcher_cfg)
        transport = ZenohTransport.open(options, loop)
        try:
            coordinator = Coordinator(transport, run, scenario.agent_ids, speed=speed, duration=duration,
                                      start_token=token)
            coordinator.display = LiveSummary(out / "agents", scenario.agent_ids, duration, f"run {run}",
                                              rates={a: scenario.runtime.rate_of(a) for a in scenario.agent_ids},
                                              speed=speed)
            started = time.monotonic()
            await coordinator.wait_present(presence_timeout, procs)
            presence_s = time.monotonic() - started
            await coordinator.start_and_follow()
            hung: set[str] = set()  # processes stopped by a signal after the end (they had flushed)
            codes = per_agent(await _stop_all(procs, grace=10.0, signalled=hung), groups)  # they end by themselves
            hung = {a for g in groups if g[0] in hung for a in g}
        finally:
            transport.close()
        return {"exit_codes": codes, "presence_s": presence_s, "events": coordinator.events, "t0": coordinator.t0,
                "stopped_after_end": sorted(hung), "data_run": keys.data_run_id(run, coordinator.t0), "signed": True,
                "secure": secure, "cpus": [cpus[g[0]] for g in groups] if cpus else []}
    except BaseException:
        await _stop_all(procs, grace=0.0)
        raise


def run_to_dir(scenario: Scenario, out: Path, *, speed: float | None = None, duration: float | None = None,
               run: str | None = None, seed: int = 0, config: str | None = None, cfg: Sequence[str] = (),
               secure: bool = False, agents_per_process: int | str = 1,
               groups: list[list[str]] | None = None) -> dict[str, Any]:
    """``lftrack run``: launch, then write the run directory. Returns the metrics.

    ``seed`` seeds the agents' tick jitter and link faults (the scenario's ``[network]``), as in virtual runs;
    ``run`` is the run id (default a fresh one); ``config`` and ``cfg`` are zenoh settings for every session;
    ``secure`` runs it with mutual TLS and access control (:func:`launch`). ``agents_per_process`` (an integer or
    ``"auto"``) or explicit ``groups`` put several agents in one process (:mod:`~lftrack.agents.runtime.host`)."""
    groups = groups or host_groups(scenario.agent_ids, agents_per_process, links=traffic(scenario))
    speed = speed or scenario.runtime.speed
    duration = duration or scenario.duration
    run = keys.validate_run_id(run) if run is not None else keys.new_run_id()
    with RunDir(out, "run", fresh=True) as rundir:
        rundir.write_json("scenario.json", scenario_record(scenario))
        seen = asyncio.run(interruptible(launch(scenario, out, run=run, speed=speed, duration=duration, seed=seed,
                                                config=config, cfg=cfg, secure=secure, groups=groups)))
        records = {a: read_records(out / "agents" / f"{a}.telemetry") for a in scenario.agent_ids
                   if (out / "agents" / f"{a}.telemetry").exists()}
        deaths = mark_deaths(records, seen["exit_codes"], events=seen["events"], duration=duration,
                             stopped_after_end=seen["stopped_after_end"])
        ticked = sorted(a for a in scenario.agent_ids if any(r.get("k") == "tick" for r in records.get(a, [])))
        if not ticked or "leader" not in ticked:
            raise RuntimeError(f"no telemetry from {sorted(set(scenario.agent_ids) - set(ticked))}"
                               + (f" ({summary(deaths)})" if deaths else "") + f"; see {out / 'logs'}"
                               + "".join("\n" + _log_tail(out / "logs" / f"{d['agent']}.log") for d in deaths))
        links = traffic(scenario)
        between = cut(groups, links) / max(sum(links.values()), 1)  # the share of the messages per second
        extra = {"launcher": {**seen, "speed": speed, "run": run, "processes": len(groups), "groups": groups,
                              "between_processes": between}, "deaths": deaths}
        try:
            metrics = write_distributed_run(rundir, scenario, records, kind="run", duration=duration, speed=speed,
                                            extra=extra)
        except OSError as exc:  # disk full: say what the agents did too
            if deaths:
                exc.add_note(f"agent process(es) died before: {summary(deaths)}")
            raise
        if deaths:
            rundir.finish("degraded", f"agent process(es) died: {summary(deaths)}; the results hold what every "
                          "agent flushed, their data ends there")
        return metrics


def _log_tail(path: Path, lines: int = 8) -> str:
    try:
        text = path.read_text(errors="replace").splitlines()[-lines:]
    except OSError:
        return f"--- {path.name}: (no log)"
    return f"--- {path.name}:\n" + "\n".join(text)


async def interruptible(main: Any) -> Any:
    """Run ``main``; SIGINT/SIGTERM cancel it (children are stopped) and surface as KeyboardInterrupt.

    The handlers in place before are restored after (asyncio would leave the default ones)."""
    loop = asyncio.get_running_loop()
    task = asyncio.ensure_future(main)
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig in before:
        loop.add_signal_handler(sig, task.cancel)
    try:
        return await task
    except asyncio.CancelledError:
        raise KeyboardInterrupt from None
    finally:
        for sig, handler in before.items():
            loop.remove_signal_handler(sig)
            if handler is not None:
                signal.signal(sig, handler)
