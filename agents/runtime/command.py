"""The one spelling of an agent's command line (``lftrack agent ...``), for every place that starts agents.

:func:`agent_command` gives the arguments after the program; the local launcher and the netns lab run
them with this interpreter (:func:`python_command`), and ``lftrack compose`` puts them (after the
subcommand, which its supervisor script supplies) into each service's ``command:``. Flags are those of
:func:`lftrack.agents.cli.build_parser`, in a fixed order, so the same inputs give the same list.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from lftrack.scenarios import Scenario

__all__ = ["AGENT", "HOST", "agent_command", "agent_scenario_file", "host_command", "python_command"]

AGENT = "agent"  # the subcommand of one agent
HOST = "host"  # the subcommand of several agents in one process


def _number(value: float) -> str:
    """Exact and plain: ``86400`` for an int, ``repr`` of the float otherwise (``2.0``, ``0.1``)."""
    if isinstance(value, bool):
        raise TypeError(f"expected a number, got {value!r}")
    return str(value) if isinstance(value, int) else repr(float(value))


def agent_command(scenario_source: str, agent_id: str, *, run: str | None, out: str | Path, listen: Sequence[str] = (),
                  connect: Sequence[str] = (), speed: float | None = None, duration: float | None = None,
                  start_timeout: float | None = None, cfg: Sequence[str] = (), mode: str | None = None,
                  config: str | None = None, secure: str | Path | None = None,
                  extra: Sequence[str] = ()) -> list[str]:
    """``["agent", "--scenario", scenario_source, "--id", agent_id, ...]``: the ``lftrack`` arguments of one agent.

    ``run`` is the run id (``None``: no ``--run``, the agent takes ``$LFTRACK_RUN`` or the run its ``--secure``
    certificates were made for); ``out`` is its telemetry folder; ``listen``/``connect`` zenoh endpoints
    (``-l``/``-e``, one flag each), ``cfg`` zenoh ``KEY:VALUE`` entries, ``mode`` ``peer`` or ``client``,
    ``config`` a zenoh configuration file (``-c``), ``secure`` a certificate folder of ``lftrack certs``
    (``--secure``); ``speed``, ``duration`` and ``start_timeout`` are left to the agent's defaults when ``None``;
    ``extra`` is appended as is.
    """
    return _command(AGENT, scenario_source, ("agent_id", "--id", agent_id), run=run, out=out, listen=listen,
                    connect=connect, speed=speed, duration=duration, start_timeout=start_timeout, cfg=cfg, mode=mode,
                    config=config, secure=secure, extra=extra)


def host_command(scenario_source: str, agent_ids: Sequence[str], *, run: str | None, out: str | Path,
                 listen: Sequence[str] = (), connect: Sequence[str] = (), speed: float | None = None,
                 duration: float | None = None, start_timeout: float | None = None, cfg: Sequence[str] = (),
                 mode: str | None = None, config: str | None = None, secure: str | Path | None = None,
                 extra: Sequence[str] = ()) -> list[str]:
    """``["host", "--scenario", scenario_source, "--agents", "a,b,...", ...]``: many agents in one process, with
    the flags of :func:`agent_command` (one Zenoh session for all of them)."""
    if isinstance(agent_ids, str) or not agent_ids or not all(isinstance(a, str) and a for a in agent_ids):
        raise ValueError(f"agent_ids must be a non-empty sequence of non-empty strings, got {agent_ids!r}")
    return _command(HOST, scenario_source, ("agent_ids", "--agents", ",".join(agent_ids)), run=run, out=out,
                    listen=listen, connect=connect, speed=speed, duration=duration, start_timeout=start_timeout,
                    cfg=cfg, mode=mode, config=config, secure=secure, extra=extra)


def _command(sub: str, scenario_source: str, who: tuple[str, str, str], *, run: str | None, out: str | Path,
             listen: Sequence[str], connect: Sequence[str], speed: float | None, duration: float | None,
             start_timeout: float | None, cfg: Sequence[str], mode: str | None, config: str | None,
             secure: str | Path | None, extra: Sequence[str]) -> list[str]:
    """The arguments of ``sub``; ``who`` is (parameter name, flag, value) of the agent(s) it runs."""
    for name, value in (("scenario_source", scenario_source), (who[0], who[2]), ("run", run)):
        if (not isinstance(value, str) or not value) and not (name == "run" and value is None):
            raise ValueError(f"{name} must be a non-empty string, got {value!r}")
    args = [sub, "--scenario", scenario_source, who[1], who[2], *(["--run", run] if run else []), "--out", str(out)]
    if start_timeout is not None:
        args += ["--start-timeout", _number(start_timeout)]
    if mode is not None:
        args += ["--mode", mode]
    if config is not None:
        args += ["-c", str(config)]
    if secure is not None:
        args += ["--secure", str(secure)]
    for flag, values in (("-l", listen), ("-e", connect), ("--cfg", cfg)):
        if isinstance(values, str):
            raise TypeError(f"{flag}: expected a sequence of strings, got the string {values!r}")
        for value in values:
            args += [flag, value]
    for flag, number in (("--speed", speed), ("--duration", duration)):
        if number is not None:
            args += [flag, _number(number)]
    return [*args, *extra]


def python_command(args: Sequence[str]) -> list[str]:
    """``[sys.executable, "-m", "lftrack", *args]``: ``args`` run by this interpreter's lftrack."""
    return [sys.executable, "-m", "lftrack", *args]


def agent_scenario_file(scenario: Scenario, folder: Path) -> Path:
    """Write ``scenario`` as the table agents load (``folder/scenario.json``) and return its path.

    Agents started on this machine load this copy, not the scenario's original file: so a scenario built or
    changed in Python runs as it is (see :func:`lftrack.scenarios.scenario_spec`)."""
    from lftrack.scenarios import scenario_spec

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "scenario.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(scenario_spec(scenario), indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path
