"""Agents hosted together (``lftrack host``: one process, one Zenoh session) in real runs, checked by what holds at
any CPU load (:func:`~lftrack.agents.testing.soundness.assert_sound`): the run completes, equals its replay to the
bit, every tick slot is ticked or counted missed, and messages flow — between hosted neighbours, and between a host
and agents in their own processes. Tracking quality is a virtual-time property (tests/integration/
test_real_runs_replay.py); on-time shares are a benchmark (bench/agent_host.py)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lftrack import scenarios
from lftrack.agents.cli_output import layout_line
from lftrack.agents.runtime.grouping import cut, traffic
from lftrack.agents.runtime.host import host_cpus, usable_cpus
from lftrack.agents.runtime.launch import run_to_dir
from lftrack.agents.runtime.telemetry import read_records
from lftrack.agents.testing.soundness import assert_sound

pytestmark = [pytest.mark.integration]

FAULTS = ('\n[network]\nseed = 3\n[network.default]\ndelay = {kind = "constant", value = 0.02}\n'
          'loss = {kind = "bernoulli", p = 0.1}\n')


def _scenario(tmp_path: Path, faults: str = "") -> scenarios.Scenario:
    text = Path(scenarios.shipped()["paper-first-order"]).read_text().replace("rate_hz = 200.0", "rate_hz = 50.0")
    assert "rate_hz = 50.0" in text
    path = tmp_path / "paper-50hz.toml"
    path.write_text(text + faults)
    return scenarios.load(path)


def _processes(run_dir: Path) -> int:
    return json.loads((run_dir / "metrics.json").read_text())["launcher"]["processes"]


def test_a_host_of_every_agent_equals_its_replay(tmp_path: Path) -> None:
    scenario = _scenario(tmp_path)
    run_to_dir(scenario, tmp_path / "run", speed=1.0, duration=10.0, agents_per_process=len(scenario.agent_ids))
    assert _processes(tmp_path / "run") == 1
    assert_sound(tmp_path / "run", min_delivery=0.9)
    n = len(scenario.agent_ids)
    for j, agent in enumerate(scenario.agent_ids):  # one telemetry file per agent, each with its own start and stats
        records = read_records(tmp_path / "run" / "agents" / f"{agent}.telemetry")
        starts = [r for r in records if r["k"] == "event" and r["what"] == "start"]
        assert [s["agent"] for s in starts] == [agent]
        assert starts[0].get("phase", 0.0) == j / n  # the host spread its agents' ticks over the period
        assert sum(r["k"] == "stats" for r in records) == 1


def test_a_mixed_run_of_hosts_and_processes_is_sound(tmp_path: Path) -> None:
    """leader+f1+f2 in one host, f3 alone, f4+f5 in another host, with delay and loss on every link (each hosted
    agent's FaultyTransport on the shared session)."""
    scenario = _scenario(tmp_path, FAULTS)
    groups = [["leader", "f1", "f2"], ["f3"], ["f4", "f5"]]
    metrics = run_to_dir(scenario, tmp_path / "run", speed=1.0, duration=10.0, groups=groups)
    assert _processes(tmp_path / "run") == 3
    launcher = metrics["launcher"]
    assert launcher["groups"] == groups
    links = traffic(scenario)
    assert launcher["between_processes"] == cut(groups, links) / sum(links.values()) > 0
    assert layout_line(launcher) == ("layout: 6 agents in 3 processes (up to 3 each); "
                                     f"{100 * launcher['between_processes']:.0f}% of the messages go between "
                                     "processes")
    assert layout_line({**launcher, "groups": [[a] for a in scenario.agent_ids]}) is None
    assert_sound(tmp_path / "run", min_delivery=0.9)  # the links' injected loss is allowed for
    faults = metrics["network"]["links"]
    assert sum(c["lost"] for c in faults.values()) > 0  # the faults were applied by the hosted agents too
    assert {link.split("->")[0] for link, c in faults.items() if c["sent"]} == set(scenario.agent_ids)
    assert (tmp_path / "run" / "logs" / "f2.log").resolve() == (tmp_path / "run" / "logs" / "leader.log").resolve()


def test_one_host_per_cpu_runs_each_on_a_cpu_of_its_own(tmp_path: Path) -> None:
    """One host per CPU this process may use: each host pins itself to one (``lftrack host --cpu``)."""
    scenario = _scenario(tmp_path)
    n = len(usable_cpus())
    groups = [["leader", "f1", "f2"], ["f3", "f4", "f5"]] if n == 2 else [list(scenario.agent_ids)]
    metrics = run_to_dir(scenario, tmp_path / "run", speed=1.0, duration=5.0, groups=groups)
    cpus = json.loads((tmp_path / "run" / "metrics.json").read_text())["launcher"]["cpus"]
    assert cpus == metrics["launcher"]["cpus"] == host_cpus(groups)  # [] unless this machine has 2 usable CPUs
    for group, cpu in zip(groups, cpus, strict=False):
        assert f"hosted 3 agents on CPU {cpu}" in (tmp_path / "run" / "logs" / f"{group[0]}.log").read_text()
    if cpus:
        assert layout_line(metrics["launcher"]).endswith(f"each on a CPU of its own ({cpus[0]}, {cpus[1]})")
    assert_sound(tmp_path / "run", min_delivery=0.9)
