"""``lftrack run``: every agent as its own OS process over Zenoh on this machine, then the run directory.

The launcher spawns the agents *before* it opens its own Zenoh session (no fork after open), waits
until every agent's liveliness token is present, hands out ``t0``, shows progress, stops the agents
(SIGTERM, then SIGKILL for any that hang), merges their telemetry and writes the run directory.
No router, no configuration: each agent listens on a free loopback port and connects to its neighbours.
"""

from __future__ import annotations

import asyncio
import signal
import time
from pathlib import Path
from typing import Any

from lftrack.agents.rundir import RunDir, require_fresh_telemetry, scenario_record
from lftrack.agents.runtime.command import agent_command, agent_scenario_file, python_command
from lftrack.agents.runtime.coordinator import Coordinator, PresenceTimeout
from lftrack.agents.runtime.results import write_distributed_run
from lftrack.agents.runtime.summary import LiveSummary
from lftrack.agents.runtime.telemetry import read_records
from lftrack.scenarios import Scenario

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


async def _spawn(source: Path, agent: str, *, run: str, listen: str, connect: list[str], out: Path,
                 speed: float, duration: float, seed: int) -> asyncio.subprocess.Process:
    log = open(out / "logs" / f"{agent}.log", "wb")  # noqa: SIM115 (handed to the child)
    args = python_command(agent_command(str(source), agent, run=run, out=out / "agents", listen=[listen],
                                        connect=connect, speed=speed, duration=duration,
                                        extra=["--seed", str(seed)] if seed else ()))
    try:
        return await asyncio.create_subprocess_exec(*args, stdin=asyncio.subprocess.DEVNULL, stdout=log,
                                                    stderr=asyncio.subprocess.STDOUT, start_new_session=True)
    finally:
        log.close()


async def _stop_all(procs: dict[str, asyncio.subprocess.Process], grace: float) -> dict[str, int | None]:
    """Wait up to ``grace`` s for a clean exit, then SIGTERM, then SIGKILL. Returns exit codes."""

    async def settle(proc: asyncio.subprocess.Process) -> None:
        try:
            await asyncio.wait_for(proc.wait(), grace)
            return
        except TimeoutError:
            pass
        for sig in (signal.SIGTERM, signal.SIGKILL):
            if proc.returncode is None:
                proc.send_signal(sig)
                try:
                    await asyncio.wait_for(proc.wait(), 3.0)
                except TimeoutError:
                    continue

    await asyncio.gather(*(settle(p) for p in procs.values()))
    return {a: p.returncode for a, p in procs.items()}


async def launch(scenario: Scenario, out: Path, *, run: str, speed: float, duration: float, seed: int = 0,
                 presence_timeout: float = 60.0) -> dict[str, Any]:
    """Run ``scenario`` as real processes; returns what the launcher saw (exit codes, presence events)."""
    from lftrack.transport.zenoh_link import ZenohOptions, ZenohTransport, free_tcp_endpoint

    (out / "logs").mkdir(parents=True, exist_ok=True)
    source = agent_scenario_file(scenario, out / "agents")  # the scenario as it is, also if built in Python
    endpoints = {a: free_tcp_endpoint() for a in scenario.agent_ids}
    dials = mesh(scenario, endpoints)
    procs: dict[str, asyncio.subprocess.Process] = {}
    try:
        for agent in scenario.agent_ids:
            procs[agent] = await _spawn(source, agent, run=run, listen=endpoints[agent], connect=dials[agent],
                                        out=out, speed=speed, duration=duration, seed=seed)
        loop = asyncio.get_running_loop()
        transport = ZenohTransport.open(ZenohOptions(connect=list(endpoints.values())), loop)
        try:
            coordinator = Coordinator(transport, run, scenario.agent_ids, speed=speed, duration=duration)
            coordinator.display = LiveSummary(out / "agents", scenario.agent_ids, duration, f"run {run}",
                                              rates={a: scenario.runtime.rate_of(a) for a in scenario.agent_ids},
                                              speed=speed)
            started = time.monotonic()
            await coordinator.wait_present(presence_timeout, procs)
            presence_s = time.monotonic() - started
            await coordinator.start_and_follow()
            codes = await _stop_all(procs, grace=10.0)  # agents end by themselves; the coordinator stays up
        finally:
            transport.close()
        return {"exit_codes": codes, "presence_s": presence_s, "events": coordinator.events, "t0": coordinator.t0}
    except BaseException:
        await _stop_all(procs, grace=0.0)
        raise


def run_to_dir(scenario: Scenario, out: Path, *, speed: float | None = None, duration: float | None = None,
               run: str | None = None, seed: int = 0) -> dict[str, Any]:
    """``lftrack run``: launch, then write the run directory. Returns the metrics.

    ``seed`` seeds the agents' tick jitter and link faults (the scenario's ``[network]``), as in virtual runs."""
    speed = speed or scenario.runtime.speed
    duration = duration or scenario.duration
    run = run or f"run{int(time.time() * 1000) % 10**9}"
    require_fresh_telemetry(out)
    with RunDir(out, "run") as rundir:
        rundir.write_json("scenario.json", scenario_record(scenario))
        seen = asyncio.run(interruptible(launch(scenario, out, run=run, speed=speed, duration=duration, seed=seed)))
        failed = {a: code for a, code in seen["exit_codes"].items() if code != 0}
        if failed:
            raise RuntimeError(f"agent process(es) failed with exit codes {failed}; their logs:\n"
                               + "\n".join(_log_tail(out / "logs" / f"{a}.log") for a in failed))
        records = {a: read_records(out / "agents" / f"{a}.telemetry") for a in scenario.agent_ids
                   if (out / "agents" / f"{a}.telemetry").exists()}
        missing = sorted(a for a in scenario.agent_ids if not any(r.get("k") == "tick" for r in records.get(a, [])))
        if missing:
            raise RuntimeError(f"no telemetry from {missing}; see {out / 'logs'}")
        extra = {"launcher": {**seen, "speed": speed, "run": run}}
        return write_distributed_run(rundir, scenario, records, kind="run", duration=duration, speed=speed,
                                     extra=extra)


def _log_tail(path: Path, lines: int = 8) -> str:
    try:
        text = path.read_text(errors="replace").splitlines()[-lines:]
    except OSError:
        return f"--- {path.name}: (no log)"
    return f"--- {path.name}:\n" + "\n".join(text)


async def interruptible(main: Any) -> Any:
    """Run ``main``; SIGINT/SIGTERM cancel it (children are stopped) and surface as KeyboardInterrupt."""
    loop = asyncio.get_running_loop()
    task = asyncio.ensure_future(main)
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, task.cancel)
    try:
        return await task
    except asyncio.CancelledError:
        raise KeyboardInterrupt from None
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
