"""How an agent host groups agents into processes and connects the processes' sessions (no processes here)."""

from __future__ import annotations

from pathlib import Path

import pytest

from lftrack import scenarios
from lftrack.agents.cli import build_parser
from lftrack.agents.runtime.command import agent_command, host_command
from lftrack.agents.runtime.grouping import EXACT_UP_TO, cut, grouped, traffic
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


def _clique(names: list[str]) -> dict[frozenset[str], int]:
    return {frozenset((a, b)): 2 for i, a in enumerate(names) for b in names[i + 1:]}


def test_two_cliques_joined_by_one_link_are_cut_at_that_link() -> None:
    left, right = [f"a{k}" for k in range(6)], [f"b{k}" for k in range(6)]
    links = {**_clique(left), **_clique(right), frozenset(("a5", "b0")): 2}
    ids = [a for pair in zip(left, right, strict=True) for a in pair]  # interleaved: scenario order cuts badly
    groups = grouped(ids, [6, 6], links)
    assert sorted(map(sorted, groups)) == [left, right] and cut(groups, links) == 2
    assert cut(groups_of(ids, 6), links) > 2 * 9
    assert all(g == [a for a in ids if a in g] for g in groups)  # each group in scenario order


def _swap_gain(groups: list[list[str]], links: dict[frozenset[str], int]) -> int:
    """The most messages between groups that swapping one pair of agents would save (brute force)."""
    base, best = cut(groups, links), 0
    for i, g in enumerate(groups):
        for h in groups[i + 1:]:
            for a in g:
                for b in h:
                    swapped = [[b if x == a else a if x == b else x for x in grp] for grp in groups]
                    best = max(best, base - cut(swapped, links))
    return best


@pytest.mark.parametrize("name", ["plane-random-20", "paper-first-order", "paper-second-order"])
@pytest.mark.parametrize("k", [2, 3, 7])
def test_graph_groups_keep_the_sizes_and_cut_fewer_messages(name: str, k: int) -> None:
    scenario = scenarios.load(name)
    ids, links = scenario.agent_ids, traffic(scenario)
    order = groups_of(ids, k)
    groups = host_groups(ids, k, links=links)
    assert [len(g) for g in groups] == [len(g) for g in order]
    assert sorted(a for g in groups for a in g) == sorted(ids)
    assert cut(groups, links) <= cut(order, links)
    assert _swap_gain(groups, links) == 0  # no swap of two agents between groups cuts more
    assert host_groups(ids, k, links=links) == groups  # deterministic
    assert host_groups(ids, 1, links=links) == [[a] for a in ids]


def test_graph_groups_of_a_random_graph_cut_far_fewer_messages() -> None:
    scenario = PLANE
    links = traffic(scenario)
    rate = scenario.runtime.rate_hz  # messages per second: one per tick each way between followers, one from the leader
    assert sum(links.values()) == rate * (2 * len(scenario.graph.edges) + int((scenario.graph.b > 0).sum()))
    order, groups = groups_of(scenario.agent_ids, 7), host_groups(scenario.agent_ids, 7, links=links)
    assert cut(groups, links) < 0.75 * cut(order, links), (cut(groups, links), cut(order, links))


def test_large_runs_are_grouped_by_the_bounded_search() -> None:
    """Beyond EXACT_UP_TO agents the swaps look at the likely candidates only: sizes kept, every agent once, still
    far fewer messages between groups than scenario order."""
    from lftrack.agents.core.graph import random_connected

    g = random_connected(EXACT_UP_TO + 50, (EXACT_UP_TO + 50) // 2, seed=4)
    ids = ["leader", *g.ids]
    links = {frozenset((g.ids[i], g.ids[j])): 2.0 for i, j, _ in g.edges} | {frozenset(("leader", "f1")): 1.0}
    order = groups_of(ids, 60)
    groups = grouped(ids, [len(x) for x in order], links)
    assert [len(x) for x in groups] == [len(x) for x in order]
    assert sorted(a for x in groups for a in x) == sorted(ids)
    grown = grouped(ids, [len(x) for x in order], links, max_swaps=0)
    assert cut(groups, links) < cut(grown, links) < 0.6 * cut(order, links)


def test_traffic_counts_each_agents_own_tick_rate(tmp_path: Path) -> None:
    text = Path(scenarios.shipped()["paper-first-order"]).read_text()
    path = tmp_path / "rates.toml"
    path.write_text(text + "\n[runtime.rates]\nf1 = 400.0\n")
    scenario = scenarios.load(path)
    rate, links = scenario.runtime.rate_hz, traffic(scenario)
    assert scenario.runtime.rate_of("f1") == 400.0 != rate
    g = scenario.graph
    for i, j, _ in g.edges:
        a, b = g.ids[i], g.ids[j]
        assert links[frozenset((a, b))] == scenario.runtime.rate_of(a) + scenario.runtime.rate_of(b)
    assert all(links[frozenset(("leader", f))] == rate for f, b in zip(g.ids, g.b, strict=True) if b > 0)


def test_bad_groups_are_refused() -> None:
    with pytest.raises(ValueError, match="add up"):
        grouped(["a", "b"], [1], {})
    with pytest.raises(ValueError, match="add up"):
        grouped(["a", "b"], [2, 0], {})
    with pytest.raises(ValueError, match="join two of the agents"):
        grouped(["a", "b"], [1, 1], {frozenset(("a", "z")): 1})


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
    assert flags == set(vars(ns)) - {"agents", "cpu", "handler", "command"}  # the same flags as `agent`, and --cpu
    assert ns.cpu is None and build_parser().parse_args([*args, "--cpu", "1"]).cpu == 1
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
