"""``lftrack compose``: a docker-compose file for a scenario, one service per agent (or per K) plus the collector.

Every agent listens on ``tcp/0.0.0.0:7447`` in its own container and dials the neighbours it talks to
with a larger index (:func:`lftrack.agents.runtime.launch.mesh`, endpoints ``tcp/<service>:7447``); it starts
once those are healthy (their port is open). The ``collector`` service (``lftrack collect``) dials
every agent, coordinates the run and writes the run directory into ``${LFTRACK_RUN_DIR}``. The agents'
telemetry goes through the named volume ``telemetry``. With ``--agents-per-container K`` the services are
``host1``, ``host2``, ... each running K agents with ``lftrack host`` on one Zenoh session (grouped and connected
as ``lftrack run --agents-per-process K`` does: :mod:`lftrack.agents.runtime.host`).

A small ``/bin/sh`` supervisor runs each agent: it forwards SIGTERM/SIGINT, and restarts the agent after a
clean exit (the end of the run, or its coordinator vanished because the agent was cut off) so that it
can rejoin; the collector re-sends the start to agents that come back. Setting ``LFTRACK_ROUTER``
(e.g. ``tcp/router:7447``, profile ``router``) switches agents and collector to ``--mode client``.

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
from lftrack.agents.runtime.host import group_mesh, groups_of
from lftrack.scenarios import Scenario

__all__ = ["DEFAULT_IMAGE", "PORT", "ROUTER_IMAGE", "compose_file", "render"]

DEFAULT_IMAGE = "lftrack:latest"
ROUTER_IMAGE = "eclipse/zenoh:1.10.2"  # the zenoh version of eclipse-zenoh in pyproject.toml
PORT = 7447
TELEMETRY = "/runs/telemetry"  # inside the volume mounted on /runs (owned by the image's user)
PLUGINS = "/plugins"  # where --pythonpath is mounted in every container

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


def render(scenario: Scenario, *, scenario_ref: str, run: str = "compose", speed: float | None = None,
           image: str = DEFAULT_IMAGE, scenario_mount: str | None = None, plugins: str | None = None,
           per_container: int = 1) -> str:
    """The compose file of ``scenario``; agents load it as ``scenario_ref`` (a shipped name, or a path
    inside the containers that ``scenario_mount`` ("host:container:ro") provides). ``plugins``: a host folder
    mounted read-only on :data:`PLUGINS` and put on every container's ``PYTHONPATH`` (algorithm plug-ins that a
    scenario names as ``module:NAME``). ``per_container`` > 1: services ``host1``, ``host2``, ... each run that
    many agents (``lftrack host``, :func:`~lftrack.agents.runtime.host.groups_of`) on one Zenoh session."""
    generator = " ".join(["lftrack compose", scenario_mount.split(":")[0] if scenario_mount else scenario_ref,
                          *(["--run", run] if run != "compose" else []), *(["--speed", _fmt(speed)] if speed else []),
                          *(["--image", image] if image != DEFAULT_IMAGE else []),
                          *(["--pythonpath", plugins] if plugins else []),
                          *(["--agents-per-container", str(per_container)] if per_container != 1 else [])])
    speed = speed or scenario.runtime.speed
    groups = groups_of(scenario.agent_ids, per_container)
    hosted = per_container > 1
    service = {g[0]: f"host{k + 1}" if hosted else g[0] for k, g in enumerate(groups)}
    agents = list(service.values())  # the services that run agents
    members = {service[g[0]]: g for g in groups}
    dials = {service[g]: e for g, e in group_mesh(scenario, groups, {g: f"tcp/{n}:{PORT}"
                                                                      for g, n in service.items()}).items()}
    deps = {a: [e.split("/")[1].split(":")[0] for e in dials[a]] for a in agents}
    layout = ("one container per agent" if not hosted
              else f"{len(groups)} containers of up to {per_container} agents")
    supervisor = _AGENT_SUPERVISOR.replace("lftrack agent", "lftrack host") if hosted else _AGENT_SUPERVISOR
    mounts = (["telemetry:/runs"] + ([scenario_mount] if scenario_mount else [])
              + ([f"{plugins}:{PLUGINS}:ro"] if plugins else []))
    pythonpath = [f"    PYTHONPATH: {PLUGINS}"] if plugins else []
    head = [
        f"# lftrack: scenario {scenario.name} as {layout} ({', '.join(agents)}) plus the",
        "# collector that coordinates the run and writes the run directory.",
        f"# Generated by `{generator}`; regenerate it instead of editing it.",
        "#",
        "#   docker-compose up --abort-on-container-exit --exit-code-from collector",
        "#   docker-compose down -v",
        "#",
        "# Environment (all optional):",
        f"#   LFTRACK_IMAGE             image of agents and collector (default {image})",
        f"#   LFTRACK_SPEED             simulated seconds per wall second (default {_fmt(speed)})",
        f"#   LFTRACK_DURATION          simulated seconds (default {_fmt(scenario.duration)})",
        "#   LFTRACK_REQUIRE_TRACKING  collector exits 1 unless every follower's |x_i - x0| over the last 20 s",
        "#                             stays below this bound (default none: exit 0 once the run completed)",
        "#   LFTRACK_RUN_DIR           host folder for the run directory (default ./runs/compose)",
        "#   LFTRACK_UID, LFTRACK_GID  owner of that folder, the collector runs as it (default 1000:1000)",
        "#   LFTRACK_ROUTER            client/router topology: e.g. tcp/router:7447 with --profile router",
        "#   ZENOH_ROUTER_IMAGE        image of the router (default the official one, pulled from Docker Hub)",
        "",
        "x-agent: &agent",
        f"  image: {_q('${LFTRACK_IMAGE:-' + image + '}')}",
        "  build:",
        "    context: .",
        "    args:",
        f"      BASE_IMAGE: {_q('${LFTRACK_BASE_IMAGE:-python:3.11-slim}')}",
        "  init: true",
        "  entrypoint:",
        "    - /bin/sh",
        "    - -c",
        "    - |",
        _block(supervisor, 6),
        "    - lftrack-agent",
        "  environment:",
        f"    LFTRACK_ROUTER: {_q('${LFTRACK_ROUTER:-}')}",
        *pythonpath,
        "  volumes:",
        *[f"    - {_q(m)}" for m in mounts],
        "  healthcheck:",
        "    test: " + _flow(["CMD-SHELL", _HEALTH], 10),
        "    interval: 1s",
        "    timeout: 3s",
        "    retries: 30",
        "  stop_grace_period: 5s",
        "",
        "services:",
    ]
    body: list[str] = []
    for a in agents:
        # the supervisor runs `lftrack agent "$@"`: the command is what follows the subcommand
        command = (partial(host_command, scenario_ref, members[a]) if hosted
                   else partial(agent_command, scenario_ref, a))
        cmd = command(run=run, out=TELEMETRY, start_timeout=86400, listen=[f"tcp/0.0.0.0:{PORT}"],
                      connect=dials[a])[1:]
        body += [f"  {a}:", "    <<: *agent", "    command: " + _flow(cmd, 13)]
        if deps[a]:
            body += ["    depends_on:"]
            for d in deps[a]:
                body += [f"      {d}:", "        condition: service_healthy"]
        body.append("")
    cmd = ["--scenario", scenario_ref, "--run", run, "--telemetry", TELEMETRY, "--out", "/out",
           "--speed", f"${{LFTRACK_SPEED:-{_fmt(speed)}}}",
           "--duration", f"${{LFTRACK_DURATION:-{_fmt(scenario.duration)}}}",
           "--require-tracking", "${LFTRACK_REQUIRE_TRACKING:-none}"]
    for a in agents:
        cmd += ["-e", f"tcp/{a}:{PORT}"]
    body += [
        "  collector:",
        f"    image: {_q('${LFTRACK_IMAGE:-' + image + '}')}",
        "    build:",
        "      context: .",
        "      args:",
        f"        BASE_IMAGE: {_q('${LFTRACK_BASE_IMAGE:-python:3.11-slim}')}",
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
        f"      LFTRACK_ROUTER: {_q('${LFTRACK_ROUTER:-}')}",
        *["  " + line for line in pythonpath],
        "    volumes:",
        *[f"      - {_q(m)}" for m in ["telemetry:/runs:ro", *mounts[1:], "${LFTRACK_RUN_DIR:-./runs/compose}:/out"]],
        "    depends_on:",
        *[line for a in agents for line in (f"      {a}:", "        condition: service_healthy")],
        "",
        "  # Client/router topology (not used unless LFTRACK_ROUTER is set):",
        "  #   LFTRACK_ROUTER=tcp/router:7447 docker-compose --profile router up \\",
        "  #     --abort-on-container-exit --exit-code-from collector",
        "  router:",
        f"    image: {_q('${ZENOH_ROUTER_IMAGE:-' + ROUTER_IMAGE + '}')}",
        "    profiles: [router]",
        "    init: true",
        "    command: " + _flow(["-l", f"tcp/0.0.0.0:{PORT}", "--no-multicast-scouting"], 13),
        "",
        "volumes:",
        "  telemetry:",
    ]
    return "\n".join(head + body) + "\n"


def compose_file(name_or_path: str, *, run: str = "compose", speed: float | None = None,
                 image: str = DEFAULT_IMAGE, out: Path | None = None, pythonpath: str | Path | None = None,
                 per_container: int = 1) -> str:
    """:func:`render` for a shipped scenario name or a scenario file (bind-mounted, relative to ``out``'s folder);
    ``pythonpath``: a folder of algorithm plug-ins, bind-mounted the same way and put on ``PYTHONPATH``."""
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
                      per_container=per_container)
    inside = f"/scenario/{path.name}"
    return render(scenario, scenario_ref=inside, run=run, speed=speed, image=image,
                  scenario_mount=f"{relative(path)}:{inside}:ro", plugins=plugins, per_container=per_container)
