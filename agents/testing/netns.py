"""Agent processes in their own network namespaces on a bridge, with faults in the real network path.

::

    with NetnsLab(scenario.agent_ids) as lab:
        metrics = lab.run(scenario, out, duration=40.0, speed=4.0,
                          schedule=[(10.0, lambda: lab.cut("leader", "f1")), (20.0, lambda: lab.heal("leader", "f1"))])

Layout: a bridge ``lftb<token>`` in the root namespace holds ``10.X.Y.1/24`` (the coordinator's side); agent
``k`` gets a namespace ``lft<token>-<id>`` with ``lo`` up and a veth end ``eth0`` at ``10.X.Y.<k+2>`` and listens
on ``tcp/<ip>:7447``. A fault on the link a → b is an iptables rule in **b's** namespace on packets from a's
address (what a cable or a lossy hop does: the packets leave a and never reach b's stack); the root namespace,
the coordinator's links and the other namespaces are untouched:

- :meth:`~NetnsLab.cut` / :meth:`~NetnsLab.isolate`: ``DROP`` (or ``REJECT --reject-with tcp-reset``) both ways;
  ``isolate(mode="link")`` sets the agent's veth down instead (cuts the coordinator too);
- :meth:`~NetnsLab.drop`: ``-m statistic --mode random --probability p -j DROP``;
- :meth:`~NetnsLab.delay`: ``-j NFQUEUE``, served inside b's namespace by :func:`serve_delay_queue` (netlink from
  the standard library, no libnetfilter_queue), which holds every packet ``delay`` s and then accepts it.

Every fault is an event in :attr:`NetnsLab.record`, stamped when its rules started to go in (wall and simulated
time, and ``applied_s``, how long they took; the rules of one fault go in in parallel). So is every agent TCP
connection (one per socket) coming and going, sampled every 50 ms from ``/proc/<pid>/net/tcp`` during
:meth:`~NetnsLab.run`: that is how zenoh's detection of a dead link shows (its lease expires and it closes the
socket). ``python -m lftrack.agents.testing.netns`` runs the queue server (``delay-queue``). Everything is undone on
exit, also after an error or KeyboardInterrupt; after a SIGKILL, ``python -m lftrack.agents.testing.netns cleanup``.
Needs root, ``ip`` and ``iptables`` (:func:`check_available` says what is missing). On a Docker host the root
``FORWARD`` policy is DROP with ``br_netfilter`` on, so the lab adds an ACCEPT rule for its bridge while it lives.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import os
import secrets
import select
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from lftrack.scenarios import Scenario

__all__ = ["PORT", "NetnsCommandError", "NetnsLab", "NetnsUnavailable", "check_available", "cleanup_stale",
           "serve_delay_queue"]

PORT = 7447
_TAG = "lftrack-netns"  # iptables comment of the lab's rules in the root namespace
Action = Literal["DROP", "REJECT"]


class NetnsUnavailable(RuntimeError):
    """This machine cannot host a lab (not root, no ``ip``/``iptables``, namespaces or modules refused)."""


class NetnsCommandError(RuntimeError):
    """A setup or fault command failed; the message holds the command and its stderr."""


def _sh(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(args, capture_output=True, text=True, timeout=30, stdin=subprocess.DEVNULL)
    if check and proc.returncode != 0:
        raise NetnsCommandError(f"`{' '.join(args)}` failed ({proc.returncode}): {proc.stderr.strip()}")
    return proc


def check_available() -> None:
    """Raise :class:`NetnsUnavailable` saying why a lab cannot run here."""
    if os.geteuid() != 0:
        raise NetnsUnavailable("needs root (network namespaces, veth, iptables)")
    for tool, package in (("ip", "iproute2"), ("iptables", "iptables")):
        if shutil.which(tool) is None:
            raise NetnsUnavailable(f"no `{tool}` on PATH (apt-get install {package})")
    probe = f"lftprobe{os.getpid()}"
    try:
        _sh("ip", "netns", "add", probe)
        for rule in (["-m", "statistic", "--mode", "random", "--probability", "0.5", "-j", "DROP"],
                     ["-j", "NFQUEUE", "--queue-num", "1", "--queue-bypass"]):
            _sh("ip", "netns", "exec", probe, "iptables", "-A", "INPUT", "-s", "192.0.2.1", *rule)
    except (NetnsCommandError, OSError, subprocess.TimeoutExpired) as exc:
        raise NetnsUnavailable(f"network namespaces or iptables modules (statistic, NFQUEUE) refused: {exc}") from None
    finally:
        _sh("ip", "netns", "del", probe, check=False)


def cleanup_stale() -> list[str]:
    """Remove what killed labs left behind (every ``lft*`` namespace, bridge and tagged rule). Returns names."""
    removed = [ns for ns in _sh("ip", "netns", "list").stdout.split() if ns.startswith("lft") and "-" in ns]
    for ns in removed:
        _sh("ip", "netns", "del", ns, check=False)
    for line in _sh("ip", "-o", "link", "show", "type", "bridge").stdout.splitlines():
        name = line.split(":")[1].strip()
        if name.startswith("lftb"):
            _sh("ip", "link", "del", name, check=False)
            removed.append(name)
    for rule in _sh("iptables", "-S", "FORWARD").stdout.splitlines():
        if _TAG in rule and rule.startswith("-A "):
            _sh("iptables", "-D", *rule.split()[1:], check=False)
            removed.append(rule)
    return removed


@dataclass(frozen=True)
class Member:
    """One agent's place in the lab."""

    agent: str
    netns: str  # namespace name
    veth: str  # host side of its veth pair, a port of the bridge
    ip: str


class NetnsLab:
    """A bridge, one namespace per agent, faults between them; a context manager that undoes everything."""

    def __init__(self, agents: Sequence[str], *, token: str | None = None) -> None:
        if not 0 < len(agents) <= 250 or len(set(agents)) != len(agents):
            raise ValueError(f"need 1..250 distinct agent ids, got {list(agents)}")
        self.token = token or secrets.token_hex(3)[:5]
        self.bridge = f"lftb{self.token}"
        self._agents = list(agents)
        self.subnet = ipaddress.ip_network("10.0.0.0/24")  # chosen on entry, among the unused ones
        self.members: dict[str, Member] = {}
        self.events: list[dict[str, Any]] = []
        self._undo: list[Callable[[], object]] = []
        self._faults: dict[tuple[str, str, str], list[Callable[[], object]]] = {}
        self._procs: list[subprocess.Popen[bytes]] = []
        self._clock: tuple[float, float] | None = None  # (t0, speed) of the running scenario
        self._queue = 0

    # -- setup and teardown ------------------------------------------------------------------------------

    def __enter__(self) -> NetnsLab:
        try:
            self._setup()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def host(self) -> str:
        """The root namespace's address on the bridge (where the coordinator's packets come from)."""
        return str(self.subnet.network_address + 1)

    def _setup(self) -> None:
        self.subnet = _free_subnet()
        prefix = f"/{self.subnet.prefixlen}"
        _sh("ip", "link", "add", self.bridge, "type", "bridge")
        self._undo.append(lambda: _sh("ip", "link", "del", self.bridge, check=False))
        _sh("ip", "addr", "add", self.host + prefix, "dev", self.bridge)
        _sh("ip", "link", "set", self.bridge, "up")
        forward = ["FORWARD", "-i", self.bridge, "-o", self.bridge, "-m", "comment", "--comment",
                   f"{_TAG} {self.token}", "-j", "ACCEPT"]
        _sh("iptables", "-I", *forward)
        self._undo.append(lambda: _sh("iptables", "-D", *forward, check=False))
        for k, agent in enumerate(self._agents):
            ip = str(self.subnet.network_address + k + 2)
            m = Member(agent, f"lft{self.token}-{agent}", f"lv{self.token}{k}", ip)
            _sh("ip", "netns", "add", m.netns)
            self._undo.append(lambda m=m: _sh("ip", "netns", "del", m.netns, check=False))
            _sh("ip", "link", "add", m.veth, "type", "veth", "peer", "name", "eth0", "netns", m.netns)
            self._undo.append(lambda m=m: _sh("ip", "link", "del", m.veth, check=False))
            _sh("ip", "link", "set", m.veth, "master", self.bridge, "up")
            _sh("ip", "-n", m.netns, "addr", "add", m.ip + prefix, "dev", "eth0")
            for dev in ("eth0", "lo"):
                _sh("ip", "-n", m.netns, "link", "set", dev, "up")
            self.members[agent] = m

    def close(self) -> None:
        """Stop every process the lab started, then delete its rules, namespaces and bridge (idempotent)."""
        procs, self._procs = self._procs, []
        for proc in procs:
            _terminate(proc, grace=0.0)
        undo, self._undo = self._undo, []
        self._faults.clear()
        for step in reversed(undo):
            with contextlib.suppress(Exception):
                step()

    # -- addresses, commands, agents ---------------------------------------------------------------------

    def member(self, agent: str) -> Member:
        try:
            return self.members[agent]
        except KeyError:
            raise ValueError(f"{agent!r} is not in this lab: {sorted(self.members)}") from None

    def endpoint(self, agent: str, scheme: str = "tcp") -> str:
        """The zenoh endpoint ``agent`` listens on (``scheme`` ``tls`` in a secure run)."""
        return f"{scheme}/{self.member(agent).ip}:{PORT}"

    def popen(self, agent: str, args: Sequence[str], *, stdout: IO[bytes] | int | None = subprocess.DEVNULL,
              stderr: IO[bytes] | int | None = subprocess.STDOUT) -> subprocess.Popen[bytes]:
        """Start ``args`` inside ``agent``'s namespace; the lab stops it on exit at the latest."""
        cmd = ["ip", "netns", "exec", self.member(agent).netns, *args]
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=stdout, stderr=stderr, start_new_session=True)
        self._procs.append(proc)
        return proc

    def spawn_agent(self, agent_id: str, scenario: Scenario, run: str, out: Path, connect: Sequence[str] = (), *,
                    speed: float | None = None, duration: float | None = None, cfg: Sequence[str] = (),
                    secure: Path | None = None) -> subprocess.Popen[bytes]:
        """``lftrack agent`` in its namespace, listening on :meth:`endpoint` (``cfg``: zenoh ``KEY:VALUE``
        overrides; ``secure``: a certificate folder of ``lftrack certs``, TLS); its log in ``out/logs/<id>.log``."""
        (out / "logs").mkdir(parents=True, exist_ok=True)
        from lftrack.agents.runtime.command import agent_command, agent_scenario_file, python_command

        source = agent_scenario_file(scenario, out / "agents")
        args = python_command(agent_command(str(source), agent_id, run=run, out=out / "agents",
                                            listen=[self.endpoint(agent_id, "tls" if secure else "tcp")],
                                            connect=connect, speed=speed, duration=duration, cfg=cfg, secure=secure))
        with open(out / "logs" / f"{agent_id}.log", "wb") as log:
            return self.popen(agent_id, args, stdout=log)

    # -- faults ------------------------------------------------------------------------------------------

    def cut(self, a: str, b: str, *, action: Action = "DROP") -> None:
        """Cut the link a–b both ways: DROP (silent, a cable cut) or REJECT (TCP reset, a refused peer)."""
        self._set("cut", a, b, lambda: [self._cut_rules([(a, b), (b, a)], action)], action=action)

    def isolate(self, agent: str, *, mode: Literal["peers", "link"] = "peers") -> None:
        """Cut ``agent`` off every other agent (``peers``, the coordinator still reaches it) or set its veth
        down (``link``: nothing reaches it; the agent stops itself when it loses the coordinator)."""
        m = self.member(agent)
        if mode == "link":
            def apply() -> list[Callable[[], object]]:
                _sh("ip", "link", "set", m.veth, "down")
                return [lambda: _sh("ip", "link", "set", m.veth, "up")]
        else:
            def apply() -> list[Callable[[], object]]:
                others = [o for o in self.members if o != agent]
                return [self._cut_rules([*((agent, o) for o in others), *((o, agent) for o in others)], "DROP")]
        self._set("isolate", agent, "", apply, mode=mode)

    def rejoin(self, agent: str) -> None:
        """Undo :meth:`isolate`."""
        self._clear("isolate", agent, "", "rejoin")

    def drop(self, a: str, b: str, p: float, *, both: bool = True) -> None:
        """Drop each packet a → b (and b → a if ``both``) with probability ``p``; ``p = 0`` removes the rule."""
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"drop probability must be in [0, 1], got {p}")
        if p == 0.0:
            self._clear("drop", a, b, "drop off")
            return
        stat = ["-m", "statistic", "--mode", "random", "--probability", f"{p:.6f}", "-j", "DROP"]
        pairs = [(a, b), (b, a)] if both else [(a, b)]
        self._set("drop", a, b, lambda: [self._input_rules(pairs, stat)], p=p, both=both)

    def delay(self, a: str, b: str, seconds: float, *, both: bool = True) -> None:
        """Hold each packet a → b (and b → a if ``both``) ``seconds`` in an NFQUEUE; ``0`` removes the delay."""
        if not 0.0 <= seconds <= 60.0:
            raise ValueError(f"delay must be in [0, 60] s, got {seconds}")
        if seconds == 0.0:
            self._clear("delay", a, b, "delay off")
            return
        pairs = [(a, b), (b, a)] if both else [(a, b)]
        self._set("delay", a, b, lambda: [u for src, dst in pairs for u in self._delay_rule(src, dst, seconds)],
                  seconds=seconds, both=both)

    def heal(self, a: str, b: str) -> None:
        """Remove every fault on the link a–b (cut, drop, delay, either direction)."""
        for kind, x, y in list(self._faults):
            if kind != "isolate" and {x, y} == {a, b}:
                self._clear(kind, x, y, "heal" if kind == "cut" else f"{kind} off")

    def _set(self, kind: str, a: str, b: str, apply: Callable[[], list[Callable[[], object]]], **info: Any) -> None:
        self.member(a)
        if b:
            self.member(b)
        if (kind, a, b) in self._faults:
            self._clear(kind, a, b, None)
        undos: list[Callable[[], object]] = []
        self._faults[(kind, a, b)] = undos
        wall = time.time()
        undos += apply()
        self.event(kind, wall=wall, applied_s=round(time.time() - wall, 4), a=a, **({"b": b} if b else {}), **info)

    def _clear(self, kind: str, a: str, b: str, what: str | None) -> None:
        undos = self._faults.pop((kind, a, b), None)
        if undos is None:
            return
        wall = time.time()
        for undo in reversed(undos):
            undo()
        if what:
            self.event(what, wall=wall, applied_s=round(time.time() - wall, 4), a=a, **({"b": b} if b else {}))

    def _iptables(self, agent: str, op: str, chain: str, *rule: str) -> Callable[[], object]:
        netns = self.member(agent).netns
        _sh("ip", "netns", "exec", netns, "iptables", op, chain, *rule)
        return lambda: _sh("ip", "netns", "exec", netns, "iptables", "-D", chain, *rule, check=False)

    def _input_rules(self, pairs: Sequence[tuple[str, str]], target: Sequence[str]) -> Callable[[], object]:
        """In ``dst``'s INPUT, ``-s <src> target`` for each ``(src, dst)``, at the top, all at once (one
        ``iptables`` per rule, in parallel: an isolation is in place within one command's time). Returns the undo."""

        def insert(pair: tuple[str, str]) -> Callable[[], object]:
            return self._iptables(pair[1], "-I", "INPUT", "-s", self.member(pair[0]).ip, *target)

        def run_all(steps: Sequence[Callable[[], object]]) -> list[Any]:
            with ThreadPoolExecutor(max_workers=len(steps)) as pool:
                futures = [pool.submit(step) for step in steps]
            return [f.result() if f.exception() is None else f.exception() for f in futures]

        done = run_all([lambda pair=pair: insert(pair) for pair in pairs])
        undos = [u for u in done if callable(u)]
        errors = [e for e in done if isinstance(e, BaseException)]
        if errors:
            run_all(undos)
            raise errors[0]
        return lambda: run_all(undos)

    def _cut_rules(self, pairs: Sequence[tuple[str, str]], action: Action) -> Callable[[], object]:
        # REJECT answers with a reset; the resets themselves must pass the other side's rule
        target = (["-j", "DROP"] if action == "DROP" else
                  ["-p", "tcp", "!", "--tcp-flags", "RST", "RST", "-j", "REJECT", "--reject-with", "tcp-reset"])
        return self._input_rules(pairs, target)

    def _delay_rule(self, src: str, dst: str, seconds: float) -> list[Callable[[], object]]:
        self._queue += 1
        queue = str(self._queue)
        # this file as a script, stdlib only (-I -S): starts in ~20 ms, not the package's ~0.5 s of imports
        server = self.popen(dst, [sys.executable, "-I", "-S", __file__, "delay-queue", "--queue", queue, "--delay",
                                  repr(seconds)], stdout=subprocess.PIPE, stderr=None)
        assert server.stdout is not None
        ready, _, _ = select.select([server.stdout], [], [], 10.0)
        if not ready or server.stdout.readline().strip() != b"ready":
            _terminate(server, grace=0.0)
            raise NetnsCommandError(f"the NFQUEUE delay server for {src}->{dst} did not start (exit {server.poll()})")
        unrule = self._iptables(dst, "-A", "INPUT", "-s", self.member(src).ip, "-j", "NFQUEUE", "--queue-num", queue,
                                "--queue-bypass")
        return [lambda: _terminate(server, grace=0.0), unrule]  # undone in reverse: rule, then the server (flushes)

    # -- the record ------------------------------------------------------------------------------------

    def event(self, what: str, *, wall: float | None = None, **fields: Any) -> dict[str, Any]:
        """Log an event at ``wall`` (default: now) with, while a scenario runs, its simulated time."""
        wall = time.time() if wall is None else wall
        t = None if self._clock is None else self._clock[1] * (wall - self._clock[0])
        record = {"t": t, "wall": wall, "what": what, **fields}
        self.events.append(record)
        return record

    @property
    def record(self) -> dict[str, Any]:
        """JSON-ready: the lab's layout and every event so far."""
        return {"token": self.token, "bridge": self.bridge, "subnet": str(self.subnet), "host": self.host,
                "agents": {a: {"netns": m.netns, "ip": m.ip} for a, m in self.members.items()},
                "events": list(self.events)}

    def tcp_connections(self, agent: str, pid: int) -> set[tuple[str, int, int]]:
        """``agent``'s ESTABLISHED TCP connections (``pid`` is one of its processes) as ``(peer, local port,
        remote port)``; ``peer`` is an agent id or ``"coordinator"``."""
        names = {m.ip: a for a, m in self.members.items()} | {self.host: "coordinator"}
        try:
            lines = Path(f"/proc/{pid}/net/tcp").read_text().splitlines()[1:]
        except OSError:
            return set()
        found = set()
        for line in lines:
            fields = line.split()
            if len(fields) > 3 and fields[3] == "01":  # TCP_ESTABLISHED
                (_, local), (remote, port) = (f.split(":") for f in fields[1:3])
                ip = socket.inet_ntoa(struct.pack("<I", int(remote, 16)))
                if ip in names and names[ip] != agent:
                    found.add((names[ip], int(local, 16), int(port, 16)))
        return found

    # -- a whole scenario --------------------------------------------------------------------------------

    def run(self, scenario: Scenario, out: Path, *, duration: float | None = None, speed: float | None = None,
            schedule: Sequence[tuple[float, Callable[[], object]]] = (), run_id: str | None = None,
            presence_timeout: float = 30.0, cfg: Sequence[str] = (), secure: bool = False) -> dict[str, Any]:
        """Run ``scenario`` with ``schedule``'s actions at simulated times; write the run directory at ``out``
        (``extra={"netns": self.record}``, the launcher's record under ``"launcher"``). Returns the metrics.

        Actions run in a worker thread, one after the other; faults still in place at the end stay until
        healed or the lab's exit. ``cfg``: zenoh ``KEY:VALUE`` overrides for the agents and the coordinator;
        ``secure``: mutual TLS and the run's access control, certificates in ``out/secure`` (as ``lftrack run
        --secure``; valid for the lab's addresses)."""
        from lftrack.agents.rundir import RunDir, scenario_record
        from lftrack.agents.runtime.launch import interruptible
        from lftrack.agents.runtime.results import write_distributed_run
        from lftrack.agents.runtime.telemetry import read_records

        missing = sorted(set(scenario.agent_ids) - set(self.members))
        if missing:
            raise ValueError(f"agents {missing} of {scenario.name} have no namespace in this lab")
        speed, duration = speed or scenario.runtime.speed, duration or scenario.duration
        late = [t for t, _ in schedule if not 0.0 <= t <= duration]
        if late:
            raise ValueError(f"schedule times {late} are outside the run [0, {duration:g}] s")
        run_id = run_id or f"netns{self.token}"
        if any((out / "agents").glob("*.telemetry")):
            raise FileExistsError(f"{out / 'agents'} already holds telemetry (it is appended to): use a fresh out")
        with RunDir(out, "netns") as rundir:
            rundir.write_json("scenario.json", scenario_record(scenario))
            # SIGINT/SIGTERM cancel the run and surface as KeyboardInterrupt (so the lab is torn down)
            seen = asyncio.run(interruptible(self._run(scenario, out, run_id, speed, duration, schedule,
                                                        presence_timeout, list(cfg), secure)))
            paths = {a: out / "agents" / f"{a}.telemetry" for a in scenario.agent_ids}
            records = {a: read_records(p) for a, p in paths.items() if p.exists()}
            if len(records) < len(paths):
                raise RuntimeError(f"no telemetry from {sorted(set(paths) - set(records))}; see {out / 'logs'}")
            extra = {"launcher": {**seen, "speed": speed, "run": run_id}, "netns": self.record}
            return write_distributed_run(rundir, scenario, records, kind="netns", duration=duration, speed=speed,
                                         extra=extra)

    async def _run(self, scenario: Scenario, out: Path, run_id: str, speed: float, duration: float,
                   schedule: Sequence[tuple[float, Callable[[], object]]], presence_timeout: float,
                   cfg: list[str], secure: bool = False) -> dict[str, Any]:
        from lftrack.agents.runtime.coordinator import Coordinator
        from lftrack.agents.runtime.launch import mesh
        from lftrack.transport.zenoh_link import ZenohOptions, ZenohTransport

        ids = scenario.agent_ids
        certs, coordinator_cfg = None, list(cfg)
        if secure:
            from lftrack.agents.secure import COORDINATOR, secure_cfg, write_certs

            hosts = [self.host, *(m.ip for m in self.members.values())]
            certs = write_certs(scenario, out / "secure", run=run_id, hosts=hosts)
            coordinator_cfg += secure_cfg(certs, COORDINATOR, run=run_id)
        endpoints = {a: self.endpoint(a, "tls" if secure else "tcp") for a in ids}
        dials = mesh(scenario, endpoints)
        procs = {a: self.spawn_agent(a, scenario, run_id, out, dials[a], speed=speed, duration=duration, cfg=cfg,
                                     secure=certs)
                 for a in ids}  # before the coordinator's session opens: no fork after open
        options = ZenohOptions(connect=list(endpoints.values()), cfg=coordinator_cfg)
        transport = ZenohTransport.open(options, asyncio.get_running_loop())
        stop = asyncio.Event()
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._watch_tcp(procs, stop))
                try:
                    coordinator = Coordinator(transport, run_id, ids, speed=speed, duration=duration)
                    started = time.monotonic()
                    await coordinator.wait_present(presence_timeout, {a: _Polled(p) for a, p in procs.items()})
                    presence_s = time.monotonic() - started
                    async with asyncio.TaskGroup() as inner:
                        inner.create_task(coordinator.start_and_follow())
                        inner.create_task(self._apply(schedule, coordinator))
                    codes = await asyncio.to_thread(_wait_all, list(procs.values()), 10.0)
                finally:
                    stop.set()
        finally:
            transport.close()
            self._clock = None
        return {"exit_codes": dict(zip(procs, codes, strict=True)), "presence_s": presence_s,
                "events": coordinator.events, "t0": coordinator.t0, "secure": secure}

    async def _apply(self, schedule: Sequence[tuple[float, Callable[[], object]]], coordinator: Any) -> None:
        while coordinator.t0 is None:
            await asyncio.sleep(0.01)
        t0, speed = coordinator.t0, coordinator.speed
        self._clock = (t0, speed)
        self.event("start", t0=t0, speed=speed)
        for t, action in sorted(schedule, key=lambda item: item[0]):
            await asyncio.sleep(max(0.0, t0 + t / speed - time.time()))
            await asyncio.to_thread(action)  # iptables and queue servers take a few ms to ~0.3 s

    async def _watch_tcp(self, procs: Mapping[str, subprocess.Popen[bytes]], stop: asyncio.Event,
                         every: float = 0.05) -> None:
        """Log ``tcp up`` / ``tcp down`` events as the agents' connections come and go (one per socket: a
        peer may hold an idle duplicate connection that outlives the one zenoh uses)."""
        known: dict[str, set[tuple[str, int, int]]] = {a: set() for a in procs}
        while not stop.is_set():
            for agent, proc in procs.items():
                if proc.poll() is not None:
                    continue
                now = self.tcp_connections(agent, proc.pid)
                for what, conns in (("tcp up", now - known[agent]), ("tcp down", known[agent] - now)):
                    for peer, local, remote in sorted(conns):
                        self.event(what, agent=agent, peer=peer, ports=[local, remote])
                known[agent] = now
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), every)


class _Polled:
    """What :meth:`Coordinator.wait_present` reads of a process (``returncode``), for a ``Popen``."""

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        self._proc = proc

    @property
    def returncode(self) -> int | None:
        return self._proc.poll()


def _terminate(proc: subprocess.Popen[bytes], grace: float) -> None:
    """Wait ``grace`` s for ``proc`` to end, then SIGTERM, then SIGKILL (its whole session)."""
    for sig in (None, signal.SIGTERM, signal.SIGKILL):
        if sig is not None and proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, sig)
        try:
            proc.wait(grace if sig is None else 3.0)
            break
        except subprocess.TimeoutExpired:
            continue
    if proc.stdout is not None:
        proc.stdout.close()


def _wait_all(procs: Sequence[subprocess.Popen[bytes]], grace: float) -> list[int | None]:
    deadline = time.monotonic() + grace
    for proc in procs:
        _terminate(proc, max(0.0, deadline - time.monotonic()))
    return [p.returncode for p in procs]


def _free_subnet() -> ipaddress.IPv4Network:
    """A random ``10.X.Y.0/24`` that no interface or route of the root namespace overlaps."""
    used = [ipaddress.ip_network(w, strict=False) for line in _sh("ip", "-4", "-o", "addr").stdout.splitlines()
            for w in line.split() if "/" in w and w[0].isdigit()]
    used += [ipaddress.ip_network(line.split()[0]) for line in _sh("ip", "-4", "route").stdout.splitlines()
             if line and line[0].isdigit()]
    for _ in range(100):
        net = ipaddress.ip_network(f"10.{100 + secrets.randbelow(155)}.{secrets.randbelow(256)}.0/24")
        if not any(net.overlaps(u) for u in used):
            return net  # type: ignore[return-value]
    raise NetnsCommandError("no free 10.X.Y.0/24 subnet for the lab's bridge")


# -- NFQUEUE delay server (netlink, standard library only) -------------------------------------------------

_NFNL_SUBSYS_QUEUE = 3
_MSG_PACKET, _MSG_VERDICT, _MSG_CONFIG = 0, 1, 2
_CFG_CMD, _CFG_PARAMS, _CFG_QUEUE_MAXLEN = 1, 2, 3
_CMD_BIND, _COPY_META, _NF_ACCEPT = 1, 1, 1
_NLM_F_REQUEST, _NLM_F_ACK, _NLMSG_ERROR = 1, 4, 2
_NETLINK_NETFILTER = 12


def _attr(kind: int, payload: bytes) -> bytes:
    return struct.pack("=HH", 4 + len(payload), kind) + payload + b"\0" * (-len(payload) % 4)


def _nfmsg(msg: int, queue: int, attrs: bytes, flags: int, seq: int = 0) -> bytes:
    body = struct.pack("=BB", socket.AF_UNSPEC, 0) + struct.pack(">H", queue) + attrs
    return struct.pack("=IHHII", 16 + len(body), (_NFNL_SUBSYS_QUEUE << 8) | msg, flags, seq, 0) + body


def _messages(data: bytes) -> list[tuple[int, bytes]]:
    """Split a netlink datagram into ``(type, payload after the nlmsghdr)``."""
    out, at = [], 0
    while at + 16 <= len(data):
        length, kind = struct.unpack_from("=IH", data, at)
        if length < 16:
            break
        out.append((kind, data[at + 16:at + length]))
        at += (length + 3) & ~3
    return out


def _packet_id(payload: bytes) -> int | None:
    at = 4  # after nfgenmsg
    while at + 4 <= len(payload):
        length, kind = struct.unpack_from("=HH", payload, at)
        if length < 4:
            return None
        if kind & 0x3FFF == 1:  # NFQA_PACKET_HDR: __be32 packet_id, __be16 hw_protocol, u8 hook
            return int(struct.unpack_from(">I", payload, at + 4)[0])
        at += (length + 3) & ~3
    return None


def serve_delay_queue(queue: int, delay: float, ready: Callable[[], object] = lambda: None) -> None:
    """Bind NFQUEUE ``queue`` of this namespace; accept every packet ``delay`` s after it arrived, in order.

    Runs until SIGTERM/SIGINT, then accepts what it still holds. The kernel queue holds up to 65536 packets.
    """
    sock = socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, _NETLINK_NETFILTER)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    sock.bind((0, 0))
    config = [_attr(_CFG_CMD, struct.pack("=BBH", _CMD_BIND, 0, 0)),
              _attr(_CFG_PARAMS, struct.pack(">IB", 0, _COPY_META)),
              _attr(_CFG_QUEUE_MAXLEN, struct.pack(">I", 65536))]
    for seq, attr in enumerate(config, 1):
        sock.send(_nfmsg(_MSG_CONFIG, queue, attr, _NLM_F_REQUEST | _NLM_F_ACK, seq))
        for kind, payload in _messages(sock.recv(65536)):
            if kind == _NLMSG_ERROR and (err := struct.unpack_from("=i", payload)[0]) != 0:
                raise OSError(-err, f"NFQUEUE {queue} config step {seq}: {os.strerror(-err)}")
    held: deque[tuple[float, int]] = deque()

    def accept(packet: int) -> None:
        sock.send(_nfmsg(_MSG_VERDICT, queue, _attr(2, struct.pack(">II", _NF_ACCEPT, packet)), _NLM_F_REQUEST))

    def stop(*_: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    ready()
    try:
        while True:
            timeout = max(0.0, held[0][0] - time.monotonic()) if held else 0.5
            if select.select([sock], [], [], timeout)[0]:
                now = time.monotonic()
                for kind, payload in _messages(sock.recv(1 << 16)):
                    if kind == (_NFNL_SUBSYS_QUEUE << 8) | _MSG_PACKET and (packet := _packet_id(payload)) is not None:
                        held.append((now + delay, packet))
            now = time.monotonic()
            while held and held[0][0] <= now:
                accept(held.popleft()[1])
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        while held:
            accept(held.popleft()[1])
        sock.close()


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "delay-queue":
        serve_delay_queue(args.queue, args.delay, ready=lambda: print("ready", flush=True))
    else:
        print("\n".join(cleanup_stale()) or "nothing to clean up")
    return 0


def _parser() -> Any:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m lftrack.agents.testing.netns", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("delay-queue", help="hold the packets of an NFQUEUE for a delay (run inside a namespace)")
    p.add_argument("--queue", type=int, required=True, help="NFQUEUE number (iptables --queue-num)")
    p.add_argument("--delay", type=float, required=True, help="seconds each packet is held")
    sub.add_parser("cleanup", help="remove the namespaces, bridges and rules that killed labs left behind")
    return parser


if __name__ == "__main__":
    sys.exit(main())
