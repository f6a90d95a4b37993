"""One spelling of ``lftrack agent ...``: the launcher, the netns lab and ``lftrack compose`` all get it from
:func:`lftrack.agents.runtime.command.agent_command`, and what they start parses as the agent they mean."""

from __future__ import annotations

import asyncio
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

import lftrack
from lftrack import scenarios
from lftrack.agents import compose
from lftrack.agents.cli import build_parser
from lftrack.agents.runtime import command, launch
from lftrack.agents.runtime.command import agent_command, python_command
from lftrack.agents.testing.netns import Member, NetnsLab

SCENARIO = scenarios.load("paper-first-order")


def parsed(args: list[str]) -> dict[str, Any]:
    """The namespace ``lftrack`` parses from ``args`` (which start with the subcommand), without its handler."""
    ns = vars(build_parser().parse_args(args))
    assert ns.pop("command") == "agent"
    ns.pop("handler")
    return ns


def expected(**values: Any) -> dict[str, Any]:
    """The agent's defaults, with ``values`` (keys as argparse names them) on top."""
    return parsed(["agent", "--scenario", "-", "--id", "leader"]) | values  # --id is validated: a real one


class Spy:
    """Stands in for ``agent_command`` and remembers what it returned."""

    def __init__(self) -> None:
        self.returned: list[list[str]] = []

    def __call__(self, *args: Any, **kwargs: Any) -> list[str]:
        self.returned.append(agent_command(*args, **kwargs))
        return list(self.returned[-1])


@pytest.fixture
def spy(monkeypatch: pytest.MonkeyPatch) -> Spy:
    spy = Spy()
    for module in (command, launch, compose):
        monkeypatch.setattr(module, "agent_command", spy)
    return spy


def test_the_launcher_runs_agent_command(spy: Spy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    started: list[tuple[str, ...]] = []

    async def exec_(*args: str, **kwargs: Any) -> str:
        started.append(args)
        return "proc"

    monkeypatch.setattr(asyncio, "create_subprocess_exec", exec_)
    (tmp_path / "logs").mkdir()
    asyncio.run(launch._spawn(Path(SCENARIO.source), "f1", run="r1", listen="tcp/127.0.0.1:7001", out=tmp_path,
                              connect=["tcp/127.0.0.1:7002", "tcp/127.0.0.1:7003"], speed=2.0, duration=30.0,
                              seed=0))
    assert [list(a) for a in started] == [python_command(spy.returned[0])]
    assert started[0][:3] == (sys.executable, "-m", "lftrack")
    assert parsed(list(started[0][3:])) == expected(
        scenario=SCENARIO.source, id="f1", run="r1", out=str(tmp_path / "agents"), listen=["tcp/127.0.0.1:7001"],
        connect=["tcp/127.0.0.1:7002", "tcp/127.0.0.1:7003"], speed=2.0, duration=30.0)


def test_the_netns_lab_runs_agent_command(spy: Spy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    lab = NetnsLab(SCENARIO.agent_ids)  # not entered: no namespaces, no root needed
    lab.members = {a: Member(a, f"lft-{a}", f"veth-{a}", f"10.0.0.{k + 2}") for k, a in enumerate(SCENARIO.agent_ids)}
    started: list[list[str]] = []
    monkeypatch.setattr(lab, "popen", lambda agent, args, **kwargs: started.append(list(args)))
    lab.spawn_agent("f2", SCENARIO, "r2", tmp_path, ["tcp/10.0.0.2:7447"], speed=4.0, duration=40.0,
                    cfg=["transport/link/tx/lease:5000"])
    assert started == [python_command(spy.returned[0])]
    # local agents load the scenario as it is (written next to their telemetry), not its original file
    assert parsed(started[0][3:]) == expected(
        scenario=str(tmp_path / "agents" / "scenario.json"), id="f2", run="r2", out=str(tmp_path / "agents"),
        listen=["tcp/10.0.0.4:7447"],
        connect=["tcp/10.0.0.2:7447"], speed=4.0, duration=40.0, cfg=["transport/link/tx/lease:5000"])


def test_compose_services_run_agent_command(spy: Spy) -> None:
    doc = yaml.safe_load(compose.render(SCENARIO, scenario_ref="paper-first-order", run="stack"))
    dials = launch.mesh(SCENARIO, {a: f"tcp/{a}:{compose.PORT}" for a in SCENARIO.agent_ids})
    assert len(spy.returned) == len(SCENARIO.agent_ids)
    for agent, returned in zip(SCENARIO.agent_ids, spy.returned, strict=True):
        cmd = doc["services"][agent]["command"]  # the supervisor script runs `lftrack agent "$@"`
        assert ["agent", *cmd] == returned
        assert parsed(["agent", *cmd]) == expected(
            scenario="paper-first-order", id=agent, run="stack", out=compose.TELEMETRY, start_timeout=86400.0,
            listen=[f"tcp/0.0.0.0:{compose.PORT}"], connect=dials[agent], linger=float(compose.LINGER_S))


def test_agent_command_is_exact_and_refuses_a_bare_string() -> None:
    args = agent_command("s.toml", "leader", run="r", out=Path("/tmp/t"), listen=["tcp/[::]:7447"], mode="client",
                         speed=np.float64(0.1 + 0.2), duration=7, start_timeout=86400, extra=["--seed", "3"])
    assert args == ["agent", "--scenario", "s.toml", "--id", "leader", "--run", "r", "--out", "/tmp/t",
                    "--start-timeout", "86400", "--mode", "client", "-l", "tcp/[::]:7447",
                    "--speed", repr(0.1 + 0.2), "--duration", "7", "--seed", "3"]
    ns = parsed(args)
    assert ns["speed"] == 0.1 + 0.2 and ns["seed"] == 3 and ns["mode"] == "client"
    with pytest.raises(TypeError, match="sequence of strings"):
        agent_command("s.toml", "f1", run="r", out="o", connect="tcp/1.2.3.4:7447")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="agent_id"):
        agent_command("s.toml", "", run="r", out="o")


def test_python_command_runs_this_lftrack() -> None:
    out = subprocess.run(python_command(["agent", "--help"]), capture_output=True, text=True, timeout=60,
                         cwd=Path(lftrack.__file__).parents[1])  # the lftrack this test imported
    assert out.returncode == 0, out.stderr
    assert "--start-timeout" in out.stdout
