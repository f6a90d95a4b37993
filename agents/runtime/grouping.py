"""Which agents share a process: groups of the sizes asked, with few links between groups.

Hosted neighbours talk inside one Zenoh session. A link between two hosts costs more on both sides: the sender's
TCP hop, and on the receiver a zenoh thread taking the GIL for every sample and a wake-up of its loop (py-spy and
``/proc`` per-thread CPU of a host of 50 agents: its zenoh threads used ~40% of its CPU). So the agents of a host
are chosen along the graph: grown greedily from the first agent not yet placed (each step takes the agent with the
most messages into the group), then improved by swapping pairs of agents between groups while that cuts messages
between hosts (Kernighan–Lin style, bounded). Pure and deterministic: the same scenario gives the same groups.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from lftrack.scenarios import Scenario

__all__ = ["Traffic", "cut", "grouped", "traffic"]

Traffic = Mapping[frozenset[str], int]


def traffic(scenario: Scenario) -> dict[frozenset[str], int]:
    """Messages per tick on each link of ``scenario``: 2 between neighbouring followers (one each way), 1 from the
    leader to a follower it talks to."""
    g, ids = scenario.graph, scenario.graph.ids
    links = {frozenset((ids[i], ids[j])): 2 for i, j, _ in g.edges}
    links.update({frozenset(("leader", fid)): 1 for fid, b in zip(ids, g.b, strict=True) if b > 0})
    return links


def cut(groups: Sequence[Sequence[str]], links: Traffic) -> int:
    """Messages per tick between different groups."""
    where = {a: k for k, group in enumerate(groups) for a in group}
    return sum(w for link, w in links.items() if len({where[a] for a in link}) > 1)


def grouped(agent_ids: Sequence[str], sizes: Sequence[int], links: Traffic, *, max_swaps: int | None = None) -> \
        list[list[str]]:
    """``agent_ids`` in groups of ``sizes`` (in order; they must add up), few ``links`` between groups.

    Each group lists its agents in scenario order. ``max_swaps`` bounds the improvement (default: the number of
    agents), so the time stays bounded for any graph."""
    ids = list(agent_ids)
    if sum(sizes) != len(ids) or any(s < 1 for s in sizes) or len(set(ids)) != len(ids):
        raise ValueError(f"group sizes {list(sizes)} must be >= 1 and add up to the {len(ids)} distinct agents")
    order = {a: k for k, a in enumerate(ids)}
    nbr: dict[str, dict[str, int]] = {a: {} for a in ids}
    for link, w in links.items():
        if len(link) != 2 or not link <= order.keys():
            raise ValueError(f"link {sorted(link)} must join two of the agents")
        a, b = sorted(link)
        nbr[a][b] = nbr[b][a] = w
    where = _grow(ids, sizes, nbr, order)
    _swap(where, nbr, len(ids) if max_swaps is None else max_swaps)
    groups: list[list[str]] = [[] for _ in sizes]
    for a in ids:
        groups[where[a]].append(a)
    return groups


def _grow(ids: list[str], sizes: Sequence[int], nbr: dict[str, dict[str, int]], order: dict[str, int]) -> \
        dict[str, int]:
    where: dict[str, int] = {}
    for k, size in enumerate(sizes):
        into: dict[str, int] = {}  # messages from each unplaced agent into group k
        for _ in range(size):
            # the agent with most messages into the group; none touches it: start from the first agent left
            a = max(into, key=lambda c: (into[c], -order[c])) if into else next(c for c in ids if c not in where)
            where[a] = k
            into.pop(a, None)
            for b, w in nbr[a].items():
                if b not in where:
                    into[b] = into.get(b, 0) + w
    return where


def _swap(where: dict[str, int], nbr: dict[str, dict[str, int]], max_swaps: int) -> None:
    """Swap the pair of agents of two groups that cuts most messages, while one cuts any (at most ``max_swaps``)."""

    for _ in range(max_swaps):
        weights = {a: _weights(a, where, nbr) for a in where}
        boundary = [a for a, w in weights.items() if len(w) > 1 or where[a] not in w]
        best, pair = 0, None  # a swap that cuts messages moves at least one agent with a link out of its group
        for a in boundary:
            ga, wa = where[a], weights[a]
            for b, wb in weights.items():
                gb = where[b]
                if gb != ga:
                    gain = wa.get(gb, 0) - wa.get(ga, 0) + wb.get(ga, 0) - wb.get(gb, 0) - 2 * nbr[a].get(b, 0)
                    if gain > best:  # the first best pair in scenario order
                        best, pair = gain, (a, b)
        if pair is None:
            return
        a, b = pair
        where[a], where[b] = where[b], where[a]


def _weights(a: str, where: dict[str, int], nbr: dict[str, dict[str, int]]) -> dict[int, int]:
    """Messages from ``a`` into each group it touches."""
    out: dict[int, int] = {}
    for b, w in nbr[a].items():
        out[where[b]] = out.get(where[b], 0) + w
    return out
