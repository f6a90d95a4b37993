"""How an agent host groups agents into processes and connects the processes' sessions (no processes here)."""

from __future__ import annotations

import pytest

from lftrack import scenarios
from lftrack.agents.cli import build_parser
from lftrack.agents.runtime.command import agent_command, host_command
from lftrack.agents.runtime.host import ALONE_UP_TO, group_mesh, groups_of, host_groups, per_agent
from lftrack.agents.runtime.launch import mesh

PAPER = scenarios.load("paper-first-order")
PLANE = scenarios.load("plane-random-20")


def test_groups_keep_scenario_order_and_cover_every_agent() -> None:
    ids = PLANE.agent_ids
    for k in (1, 2, 7, len(ids), len(ids) + 5):
        groups = groups_of(ids, k)
        assert [a for g in groups for a in g] == list(ids)
        assert all(len(g) == k for g in groups[:-1]) and 1 <= len(groups[-1]) <= k
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError):
            groups_of(ids, bad)  # type: ignore[arg-type]


def test_auto_is_one_process_per_agent_for_small_runs_else_one_per_core() -> None:
    assert host_groups(PAPER.agent_ids, "auto", cores=2) == [[a] for a in PAPER.agent_ids]
    ids = [f"a{k}" for k in range(ALONE_UP_TO + 11)]
    groups = host_groups(ids, "auto", cores=2)
    assert len(groups) == 2 and [a for g in groups for a in g] == ids
    with pytest.raises(ValueError, match="auto"):
        host_groups(ids, "many")


def _links(dials: dict[str, list[str]]) -> set[frozenset[str]]:
    return {frozenset((a, b)) for a, bs in dials.items() for b in bs}


def test_singleton_groups_dial_as_the_agent_mesh() -> None:
    endpoints = {a: f"tcp/{a}:1" for a in PLANE.agent_ids}
    ours = group_mesh(PLANE, [[a] for a in PLANE.agent_ids], endpoints)
    assert {a: sorted(v) for a, v in ours.items()} == mesh(PLANE, endpoints)


def test_hosts_dial_each_neighbouring_host_once() -> None:
    groups = groups_of(PLANE.agent_ids, 4)
    names = [g[0] for g in groups]
    dials = group_mesh(PLANE, groups, {n: n for n in names})
    where = {a: g[0] for g in groups for a in g}
    talk = {frozenset((where[a], where[b])) for a, bs in mesh(PLANE, {a: a for a in PLANE.agent_ids}).items()
            for b in bs if where[a] != where[b]}
    assert _links(dials) == talk  # every pair of hosts whose agents talk is linked, no other
    assert sum(len(v) for v in dials.values()) == len(talk)  # once: never both ways
    assert all(n not in dials[n] for n in names)
    with pytest.raises(ValueError, match="exactly once"):
        group_mesh(PLANE, groups[1:], {n: n for n in names})


def test_exit_codes_of_a_host_are_its_agents() -> None:
    groups = [["leader", "f1"], ["f2"]]
    assert per_agent({"leader": 3, "f2": 0}, groups) == {"leader": 3, "f1": 3, "f2": 0}


def test_host_command_parses_as_the_host_subcommand() -> None:
    args = host_command("paper-first-order", ["leader", "f1"], run="r", out="/t", listen=["tcp/127.0.0.1:1"],
                        connect=["tcp/127.0.0.1:2"], speed=2.0, duration=5.0, extra=["--seed", "3"])
    ns = build_parser().parse_args(args)
    assert (ns.command, ns.agents, ns.run, ns.out, ns.listen, ns.connect, ns.speed, ns.duration, ns.seed) == (
        "host", "leader,f1", "r", "/t", ["tcp/127.0.0.1:1"], ["tcp/127.0.0.1:2"], 2.0, 5.0, 3)
    one = build_parser().parse_args(agent_command("paper-first-order", "f1", run="r", out="/t", listen=ns.listen,
                                                  connect=ns.connect, speed=2.0, duration=5.0, extra=["--seed", "3"]))
    flags = set(vars(one)) - {"id", "handler", "command"}
    assert flags == set(vars(ns)) - {"agents", "handler", "command"}  # the same flags as `agent`
    assert {k: getattr(one, k) for k in flags} == {k: getattr(ns, k) for k in flags}
    with pytest.raises(ValueError, match="agent_ids"):
        host_command("paper-first-order", "f1", run="r", out="/t")


def test_run_takes_agents_per_process() -> None:
    assert build_parser().parse_args(["run", "x", "--agents-per-process", "auto"]).agents_per_process == "auto"
    assert build_parser().parse_args(["run", "x", "--agents-per-process", "3"]).agents_per_process == 3
    for bad in ("0", "x"):
        with pytest.raises(SystemExit):
            build_parser().parse_args(["run", "x", "--agents-per-process", bad])



def test_an_agent_builds_only_its_own_core() -> None:
    from lftrack.agents.runtime.agent import cores_for

    every = cores_for(PLANE, "r")
    for agent in ("leader", "f7"):
        own = cores_for(PLANE, "r", only={agent})
        assert list(own) == [agent]
        assert (own[agent].senders, own[agent].targets) == (every[agent].senders, every[agent].targets)
