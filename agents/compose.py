"""``lftrack compose``: a docker-compose file for a scenario, one service per agent (or per K) plus the collector.

Every agent listens on ``tcp/0.0.0.0:7447`` in its own container and dials the neighbours it talks to
with a larger index (:func:`lftrack.agents.runtime.launch.mesh`, endpoints ``tcp/<service>:7447``); it starts
once those are healthy (their port is open). The ``collector`` service (``lftrack collect``) dials
every agent, coordinates the run and writes the run directory into ``${LFTRACK_RUN_DIR}``. No volume is
shared: each agent writes its telemetry file inside its own container and streams it over Zenoh; the collector
rebuilds every file from the stream and fetches what it missed from the agent, which lingers for it after the end
(``--linger``, :mod:`lftrack.agents.runtime.telemetry_stream`). With ``--agents-per-container K`` the services are
``host1``, ``host2``, ... each running K agents with ``lftrack host`` on one Zenoh session (grouped and connected
as ``lftrack run --agents-per-process K`` does: :mod:`lftrack.agents.runtime.host`).

A small ``/bin/sh`` supervisor runs each agent: it forwards SIGTERM/SIGINT, and restarts the agent after a
clean exit (the end of the run, or its coordinator vanished because the agent was cut off) so that it
can rejoin; the collector re-sends the start to agents that come back. Setting ``LFTRACK_ROUTER``
(e.g. ``tcp/router:7447``, profile ``router``) switches agents and collector to ``--mode client``.

The run id is ``${LFTRACK_RUN:-compose}`` unless ``--run`` fixes one: a name for the control plane (starts and
liveliness), while the estimates of every start flow under ``<run>-<t0 in ms>``
(:func:`lftrack.transport.keys.data_run_id`), so packets of an earlier run on the same id never match a later
one. ``LFTRACK_START_TOKEN``, when set, is shared by collector and agents: the agents then take only starts
signed with it.

The YAML is written by hand (no YAML library needed) so the output is stable byte for byte: the
checked-in ``docker-compose.yml`` is ``lftrack compose paper-first-order``.
"""

from __future__ import annotations

import json
import os
import re
import sys
from functools import partial
from pathlib import Path

from lftrack import scenarios
from lftrack.agents.runtime.command import agent_command, host_command
from lftrack.agents.runtime.grouping import traffic
from lftrack.agents.runtime.host import group_mesh, host_groups
from lftrack.agents.secure import COORDINATOR
from lftrack.scenarios import Scenario

__all__ = ["DEFAULT_IMAGE", "PORT", "ROUTER_IMAGE", "compose_file", "render"]

DEFAULT_IMAGE = "lftrack:latest"
ROUTER_IMAGE = "eclipse/zenoh:1.10.2"  # the zenoh version of eclipse-zenoh in pyproject.toml
PORT = 7447
TELEMETRY = "/runs/telemetry"  # in each container's own file system (/runs is owned by the image's user)
LINGER_S = 120  # after the end, an agent serves its telemetry file until the collector releases it (or this long)
PLUGINS = "/plugins"  # where --pythonpath is mounted in every container
CERTS = "/certs"  # where a secure stack mounts each container's own certificate files
CERTS_HOST = "${LFTRACK_CERTS:-./certs}"  # the host folder of `lftrack certs`, in a secure stack

RUN_ENV_DEFAULT = "${LFTRACK_RUN:-compose}"  # the stack's run id unless `lftrack compose --run` fixes one
_PLAIN = re.compile(r"[A-Za-z/_.-][A-Za-z0-9_./-]*")
_YAML_WORDS = {"y", "n", "yes", "no", "on", "off", "true", "false", "null", "~"}

# $$ is a literal $ for compose; the scripts get the command's arguments as "$@".
_AGENT_SUPERVISOR = """\
# Supervisor of `lftrack agent` (PID 1 is docker-init): forwards SIGTERM/SIGINT; restarts the
# agent after a clean exit (end of the run, or its coordinator vanished because this container
# was cut off) so that it can rejoin; exits with the agent's status when it fails.
stop=0; pid=
trap 'stop=1; [ -n "$$pid" ] && kill -TERM "$$pid" 2>/dev/null' TERM INT
if [ -n "$$LFTRACK_ROUTER" ]; then
  set -- "$$@" --mode client --cfg "connect/endpoints:[\\"$$LFTRACK_ROUTER\\"]" \\
    --cfg "listen/endpoints:[]" --cfg "connect/timeout_ms:-1"
fi
while [ "$$stop" = 0 ]; do
  lftrack agent "$$@" & pid=$$!
  wait "$$pid"; rc=$$?
  while [ "$$rc" -gt 128 ] && kill -0 "$$pid" 2>/dev/null; do wait "$$pid"; rc=$$?; done
  [ "$$stop" = 0 ] || break
  [ "$$rc" = 0 ] || exit "$$rc"
  sleep 1
done
"""

_COLLECTOR_WRAPPER = """\
if [ -n "$$LFTRACK_ROUTER" ]; then
  set -- "$$@" --mode client --cfg "connect/endpoints:[\\"$$LFTRACK_ROUTER\\"]" \\
    --cfg "connect/timeout_ms:-1"
fi
exec lftrack collect "$$@"
"""

# Healthy once the agent listens on PORT (a LISTEN entry in /proc/net/tcp: no connection to zenoh, no Python
# start-up every second); in client mode (LFTRACK_ROUTER) there is no listener, so: once the container runs.
_HEALTH = f'[ -n "$$LFTRACK_ROUTER" ] || grep -q ":{PORT:04X} 00000000:0000 0A" /proc/net/tcp'


def _q(value: str) -> str:
    """A YAML scalar: plain when unambiguous, else double-quoted (JSON strings are YAML)."""
    return value if _PLAIN.fullmatch(value) and value.lower() not in _YAML_WORDS else json.dumps(value)


def _flow(items: list[str], indent: int, width: int = 110) -> str:
    """``[a, b, ...]`` wrapped at ``width`` columns under the first item; a flag stays with its value."""
    groups: list[list[str]] = []
    for item in items:
        if groups and groups[-1][-1].startswith("-") and not item.startswith("-") and len(groups[-1]) == 1:
            groups[-1].append(item)
        else:
            groups.append([item])
    lines, line = [], "["
    for k, group in enumerate(groups):
        words = ", ".join(_q(w) for w in group) + ("]" if k == len(groups) - 1 else ",")
        if len(line) > 1 and indent + len(line) + 1 + len(words) > width:
            lines.append(line)
            line = " " * (indent + 1) + words
        else:
            line += ("" if line == "[" else " ") + words
    lines.append(line)
    return "\n".join(lines)


def _fmt(x: float) -> str:
    return f"{x:g}"


def _block(script: str, indent: int) -> str:
    return "\n".join(" " * indent + line if line else line for line in script.rstrip("\n").split("\n"))


def cert_mounts(ident: str) -> list[str]:
    """The read-only mounts of session ``ident``'s own files of ``lftrack certs`` (never another's key)."""
    return [f"{CERTS_HOST}/{name}:{CERTS}/{name}:ro" for name in ("ca.pem", "acl.json5", "run.json", f"{ident}.pem",
                                                                  f"{ident}.key")]


def render(scenario: Scenario, *, scenario_ref: str, run: str | None = None, speed: float | None = None,
           image: str = DEFAULT_IMAGE, scenario_mount: str | None = None, plugins: str | None = None,
           secure: bool = False, per_container: int = 1, swarm: bool = False) -> str:
    """The compose file of ``scenario``; agents load it as ``scenario_ref`` (a shipped name, or a path
    inside the containers that ``scenario_mount`` ("host:container:ro") provides). Without ``run``, the run id is
    ``${LFTRACK_RUN:-compose}``. ``plugins``: a host folder mounted read-only on :data:`PLUGINS` and put on every
    container's ``PYTHONPATH`` (algorithm plug-ins that a scenario names as ``module:NAME``).

    ``secure``: mutual TLS and the run's access control (``--secure``), ``tls/`` endpoints, each container with
    only its own certificate and key of ``lftrack certs`` (:func:`cert_mounts`); the run id is the one the
    certificates were made for (their ``run.json``) unless ``run`` fixes it; no router profile.

    ``per_container`` > 1: services ``host1``, ``host2``, ... each run that many agents (``lftrack host``,
    :func:`~lftrack.agents.runtime.host.host_groups`, neighbours together) on one Zenoh session (not with
    ``secure``: a container would need the keys of several agents).

    ``swarm``: the same stack for ``docker stack deploy`` (Docker Swarm, which spans machines and shares no
    volumes): no ``build``/``depends_on``/router profile (the stack format has none; agents and collector retry
    their connections until every service is up), restart policies instead (agents restart, the collector runs
    once), and the collector placed on a manager node, whose folder gets the run directory."""
    if swarm and secure:
        raise ValueError("--swarm and --secure do not go together yet: a secure stack bind-mounts each agent's key "
                         "from the host, which a swarm's other nodes do not have")
    if secure and per_container != 1:
        raise ValueError("--secure and --agents-per-container do not go together: each container holds only its "
                         "own agent's key")
    source = scenario_mount.split(":")[0] if scenario_mount else scenario_ref
    generator = " ".join(["lftrack compose", source,
                          *(["--run", run] if run is not None else []), *(["--speed", _fmt(speed)] if speed else []),
                          *(["--image", image] if image != DEFAULT_IMAGE else []),
                          *(["--pythonpath", plugins] if plugins else []), *(["--secure"] if secure else []),
                          *(["--agents-per-container", str(per_container)] if per_container != 1 else []),
                          *(["--swarm"] if swarm else [])])
    run = RUN_ENV_DEFAULT if run is None and not secure else run
    scheme = "tls" if secure else "tcp"
    speed = speed or scenario.runtime.speed
    groups = host_groups(scenario.agent_ids, per_container, links=traffic(scenario))
    hosted = per_container > 1
    service = {g[0]: f"host{k + 1}" if hosted else g[0] for k, g in enumerate(groups)}
    agents = list(service.values())  # the services that run agents
    members = {service[g[0]]: g for g in groups}
    dials = {service[g]: e for g, e in group_mesh(scenario, groups, {g: f"{scheme}/{n}:{PORT}"
                                                                      for g, n in service.items()}).items()}
    layout = ("one container per agent" if not hosted
              else f"{len(groups)} containers of up to {per_container} agents")
    supervisor = _AGENT_SUPERVISOR.replace("lftrack agent", "lftrack host") if hosted else _AGENT_SUPERVISOR
    deps = {a: [e.split("/")[1].split(":")[0] for e in dials[a]] for a in agents}
    mounts = (([scenario_mount] if scenario_mount else [])
              + ([f"{plugins}:{PLUGINS}:ro"] if plugins else []))
    pythonpath = [f"    PYTHONPATH: {PLUGINS}"] if plugins else []
    head = [
        f"# lftrack: scenario {scenario.name} as {layout} ({', '.join(agents)}) plus the",
        "# collector that coordinates the run and writes the run directory.",
        f"# Generated by `{generator}`; regenerate it instead of editing it.",
        "#",
        *(_secure_head(source) if secure else []),
        *(_SWARM_HEAD if swarm else
          ["#   docker-compose up --abort-on-container-exit --exit-code-from collector",
           "#   docker-compose down -v"]),
        "#",
        "# Environment (all optional):",
        f"#   LFTRACK_IMAGE             image of agents and collector (default {image})",
        f"#   LFTRACK_SPEED             simulated seconds per wall second (default {_fmt(speed)})",
        f"#   LFTRACK_DURATION          simulated seconds (default {_fmt(scenario.duration)})",
        "#   LFTRACK_REQUIRE_TRACKING  collector exits 1 unless every follower's |x_i - x0| over the last 20 s",
        "#                             stays below this bound (default none: exit 0 once the run completed)",
        "#   LFTRACK_RUN_DIR           host folder for the run directory (default ./runs/compose)",
        "#   LFTRACK_UID, LFTRACK_GID  owner of that folder, the collector runs as it (default 1000:1000)",
        *(["#   LFTRACK_CERTS             host folder of `lftrack certs` (default ./certs)"] if secure else
          ["#   LFTRACK_ROUTER            client/router topology: e.g. tcp/router:7447"
           + ("" if swarm else " with --profile router")]),
        *(["#   LFTRACK_RUN               run id of the stack (default compose); the estimates of each start flow",
           "#                             under <run>-<t0 in ms>, so packets of an earlier run never match"]
          if run == RUN_ENV_DEFAULT else []),
        "#   LFTRACK_START_TOKEN       a secret for collector and agents: agents take only starts signed with it",
        "#                             (default none: any peer on the stack's network can start the agents)",
        *([] if secure or swarm else
          ["#   ZENOH_ROUTER_IMAGE        image of the router (default the official one, pulled from Docker Hub)"]),
        "",
        "x-agent: &agent",
        f"  image: {_q('${LFTRACK_IMAGE:-' + image + '}')}",
        *([] if swarm else _BUILD),
        "  init: true",
        "  entrypoint:",
        "    - /bin/sh",
        "    - -c",
        "    - |",
        _block(supervisor, 6),
        "    - lftrack-agent",
        "  environment:",
        *([] if secure else [f"    LFTRACK_ROUTER: {_q('${LFTRACK_ROUTER:-}')}"]),
        f"    LFTRACK_START_TOKEN: {_q('${LFTRACK_START_TOKEN:-}')}",
        *pythonpath,
        *(["  volumes:", *[f"    - {_q(m)}" for m in mounts]] if mounts else []),
        "  healthcheck:",
        "    test: " + _flow(["CMD-SHELL", _HEALTH], 10),
        "    interval: 1s",
        "    timeout: 3s",
        "    retries: 30",
        "  stop_grace_period: 5s",
        *(["  deploy:", "    endpoint_mode: dnsrr  # a service name is its task's address (no virtual IP in between)",
           "    restart_policy:", "      condition: any", "      delay: 1s"] if swarm else []),
        "",
        "services:",
    ]
    body: list[str] = []
    for a in agents:
        # the supervisor runs `lftrack agent "$@"`: the command is what follows the subcommand
        command = (partial(host_command, scenario_ref, members[a]) if hosted
                   else partial(agent_command, scenario_ref, a))
        cmd = command(run=run, out=TELEMETRY, start_timeout=86400, listen=[f"{scheme}/0.0.0.0:{PORT}"],
                      connect=dials[a], secure=CERTS if secure else None, extra=["--linger", str(LINGER_S)])[1:]
        body += [f"  {a}:", "    <<: *agent", "    command: " + _flow(cmd, 13)]
        if secure:  # its own certificate and key besides the common mounts (a list replaces the anchor's)
            body += ["    volumes:", *[f"      - {_q(m)}" for m in [*mounts, *cert_mounts(a)]]]
        if deps[a] and not swarm:
            body += ["    depends_on:"]
            for d in deps[a]:
                body += [f"      {d}:", "        condition: service_healthy"]
        body.append("")
    cmd = ["--scenario", scenario_ref, *(["--run", run] if run else []), "--out", "/out",
           "--speed", f"${{LFTRACK_SPEED:-{_fmt(speed)}}}",
           "--duration", f"${{LFTRACK_DURATION:-{_fmt(scenario.duration)}}}",
           "--require-tracking", "${LFTRACK_REQUIRE_TRACKING:-none}", *(["--secure", CERTS] if secure else [])]
    for a in agents:
        cmd += ["-e", f"{scheme}/{a}:{PORT}"]
    body += [
        "  collector:",
        f"    image: {_q('${LFTRACK_IMAGE:-' + image + '}')}",
        *([] if swarm else ["  " + line for line in _BUILD]),
        "    init: true",
        f"    user: {_q('${LFTRACK_UID:-1000}:${LFTRACK_GID:-1000}')}",
        "    entrypoint:",
        "      - /bin/sh",
        "      - -c",
        "      - |",
        _block(_COLLECTOR_WRAPPER, 8),
        "      - lftrack-collect",
        "    command: " + _flow(cmd, 13),
        "    environment:",
        *([] if secure else [f"      LFTRACK_ROUTER: {_q('${LFTRACK_ROUTER:-}')}"]),
        f"      LFTRACK_START_TOKEN: {_q('${LFTRACK_START_TOKEN:-}')}",
        *["  " + line for line in pythonpath],
        "    volumes:",
        *[f"      - {_q(m)}" for m in [*mounts, "${LFTRACK_RUN_DIR:-./runs/compose}:/out",
                                    *(cert_mounts(COORDINATOR) if secure else [])]],
        *(["    deploy:", "      restart_policy:", "        condition: none", "      placement:",
           "        constraints: [node.role == manager]"] if swarm else
          ["    depends_on:",
           *[line for a in agents for line in (f"      {a}:", "        condition: service_healthy")]]),
        "",
        *([] if secure or swarm else _ROUTER_SERVICE),
    ]
    return "\n".join(head + body) + "\n"


_BUILD = ["  build:", "    context: .", "    args:",
          f"      BASE_IMAGE: {_q('${LFTRACK_BASE_IMAGE:-python:3.11-slim}')}"]

_SWARM_HEAD = [
    "# Docker Swarm: agents may run on any node of the swarm (an overlay network joins them, no volume is",
    "# shared); the collector runs on a manager and writes the run directory into its LFTRACK_RUN_DIR.",
    "# The image must be on every node (or in a registry they share). Then, on a manager:",
    "#",
    "#   docker stack deploy --resolve-image never -c docker-stack.yml lftrack",
    "#   docker service ps lftrack_collector   # Complete once the run directory is written",
    "#   docker stack rm lftrack",
]

_ROUTER_SERVICE = [
    "  # Client/router topology (not used unless LFTRACK_ROUTER is set):",
    "  #   LFTRACK_ROUTER=tcp/router:7447 docker-compose --profile router up \\",
    "  #     --abort-on-container-exit --exit-code-from collector",
    "  router:",
    f"    image: {_q('${ZENOH_ROUTER_IMAGE:-' + ROUTER_IMAGE + '}')}",
    "    profiles: [router]",
    "    init: true",
    "    command: " + _flow(["-l", f"tcp/0.0.0.0:{PORT}", "--no-multicast-scouting"], 13),
    "",
]

def _secure_head(source: str) -> list[str]:
    return [
        "# Secure: mutual TLS with the certificates of `lftrack certs` and the run's access control (each agent",
        "# puts only on its own keys, only the collector starts the run). Each container mounts only ca.pem,",
        "# acl.json5, run.json and its own <id>.pem/.key; the run id is the one in run.json. First:",
        "#",
        f"#   lftrack certs {source} --out certs   # a fresh run id, a CA, a key per agent",
        "#   chown -R 1000:1000 certs   # unless you are uid 1000: the containers' user reads its key",
        "#",
    ]


def compose_file(name_or_path: str, *, run: str | None = None, speed: float | None = None,
                 image: str = DEFAULT_IMAGE, out: Path | None = None, pythonpath: str | Path | None = None,
                 secure: bool = False, per_container: int = 1, swarm: bool = False) -> str:
    """:func:`render` for a shipped scenario name or a scenario file (bind-mounted, relative to ``out``'s folder);
    ``pythonpath``: a folder of algorithm plug-ins, bind-mounted the same way and put on ``PYTHONPATH``;
    ``secure``: the secure stack (:func:`render`)."""
    base = (out.parent if out else Path.cwd()).resolve()

    def relative(path: Path) -> str:
        host = os.path.relpath(path.resolve(), base)
        return host if host.startswith(("/", ".")) else f"./{host}"

    plugins = None
    if pythonpath is not None:
        if not Path(pythonpath).is_dir():
            raise ValueError(f"--pythonpath {pythonpath}: no such folder")
        plugins = relative(Path(pythonpath))
        sys.path.insert(0, str(Path(pythonpath).resolve()))  # so the scenario's plug-in loads here too
    scenario = scenarios.load(name_or_path)
    path = scenarios.resolve(name_or_path).resolve()
    shipped = {p.resolve(): name for name, p in scenarios.shipped().items()}
    if path in shipped:
        return render(scenario, scenario_ref=shipped[path], run=run, speed=speed, image=image, plugins=plugins,
                      secure=secure, per_container=per_container, swarm=swarm)
    inside = f"/scenario/{path.name}"
    return render(scenario, scenario_ref=inside, run=run, speed=speed, image=image,
                  scenario_mount=f"{relative(path)}:{inside}:ro", plugins=plugins, secure=secure,
                  per_container=per_container, swarm=swarm)
