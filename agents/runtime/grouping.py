"""Which agents share a process: groups of the sizes asked, with few messages between groups.

Hosted neighbours talk inside one Zenoh session. A link between two hosts costs more on both sides: the sender's
TCP hop, and on the receiver a zenoh thread taking the GIL for every sample and a wake-up of its loop (py-spy and
``/proc`` per-thread CPU of a host of 50 agents: its zenoh threads used ~40% of its CPU). So the agents of a host
are chosen along the graph: grown greedily from the first agent not yet placed (each step takes the agent with the
most messages into the group), then improved by swapping pairs of agents between groups while that cuts messages
between hosts (Kernighan–Lin style). Each swap is the best among the :data:`CANDIDATES` most promising agents of each
side; when none of those helps, up to :data:`EXACT_UP_TO` agents every pair is tried (so no single swap is left that
would cut more), and beyond it the improvement stops there, after at most :data:`LARGE_SWAPS` swaps, so that
start-up stays short (growth alone already gets most of the cut). Pure and
deterministic: the same scenario gives the same groups.
"""

from __future__ import annotations

import heapq
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from lftrack.scenarios import Scenario

__all__ = ["CANDIDATES", "EXACT_UP_TO", "LARGE_SWAPS", "Traffic", "cut", "grouped", "traffic"]

Traffic = Mapping[frozenset[str], float]

EXACT_UP_TO = 400  # agents: every pair of agents of two groups is tried before the improvement stops
CANDIDATES = 8  # per pair of groups, the agents that would gain most on each side
LARGE_SWAPS = 100  # beyond: swaps at most
_TINY = 1e-9  # a swap must cut more than this (messages per second): rounding cannot make a swap and its reverse pay


def traffic(scenario: Scenario) -> dict[frozenset[str], float]:
    """Messages per second on each link of ``scenario``: a follower sends each neighbour one per tick (both
    directions count), the leader one per tick to each follower it talks to (``runtime.rate_of`` each agent)."""
    g, ids, rate = scenario.graph, scenario.graph.ids, scenario.runtime.rate_of
    links = {frozenset((ids[i], ids[j])): rate(ids[i]) + rate(ids[j]) for i, j, _ in g.edges}
    links.update({frozenset(("leader", fid)): rate("leader") for fid, b in zip(ids, g.b, strict=True) if b > 0})
    return links


def cut(groups: Sequence[Sequence[str]], links: Traffic) -> float:
    """Messages (per unit of ``links``) between different groups."""
    where = {a: k for k, group in enumerate(groups) for a in group}
    return sum(w for link, w in links.items() if len({where[a] for a in link}) > 1)


def grouped(agent_ids: Sequence[str], sizes: Sequence[int], links: Traffic, *, max_swaps: int | None = None) -> \
        list[list[str]]:
    """``agent_ids`` in groups of ``sizes`` (in order; they must add up), few ``links`` between groups.

    Each group lists its agents in scenario order. ``max_swaps`` bounds the improvement (default: the number of
    agents up to :data:`EXACT_UP_TO`, else :data:`LARGE_SWAPS`)."""
    ids = list(agent_ids)
    if sum(sizes) != len(ids) or any(s < 1 for s in sizes) or len(set(ids)) != len(ids):
        raise ValueError(f"group sizes {list(sizes)} must be >= 1 and add up to the {len(ids)} distinct agents")
    order = {a: k for k, a in enumerate(ids)}
    nbr: dict[str, dict[str, float]] = {a: {} for a in ids}
    for link, w in links.items():
        if len(link) != 2 or not link <= order.keys():
            raise ValueError(f"link {sorted(link)} must join two of the agents")
        a, b = sorted(link)
        nbr[a][b] = nbr[b][a] = w
    exact = len(ids) <= EXACT_UP_TO
    where = _grow(ids, sizes, nbr, order)
    _swap(ids, where, nbr, exact, (len(ids) if exact else LARGE_SWAPS) if max_swaps is None else max_swaps)
    groups: list[list[str]] = [[] for _ in sizes]
    for a in ids:
        groups[where[a]].append(a)
    return groups


def _grow(ids: list[str], sizes: Sequence[int], nbr: dict[str, dict[str, float]], order: dict[str, int]) -> \
        dict[str, int]:
    where: dict[str, int] = {}
    for k, size in enumerate(sizes):
        into: dict[str, float] = {}  # messages from each unplaced agent into group k
        for _ in range(size):
            # the agent with most messages into the group; none touches it: start from the first agent left
            a = max(into, key=lambda c: (into[c], -order[c])) if into else next(c for c in ids if c not in where)
            where[a] = k
            into.pop(a, None)
            for b, w in nbr[a].items():
                if b not in where:
                    into[b] = into.get(b, 0) + w
    return where


def _swap(ids: list[str], where: dict[str, int], nbr: dict[str, dict[str, float]], exact: bool,
          max_swaps: int) -> None:
    """Swap the pair of agents of two groups that cuts most messages, while one cuts any (at most ``max_swaps``)."""
    weights = {a: _weights(a, where, nbr) for a in ids}
    for _ in range(max_swaps):
        pair = _likely_pair(ids, where, weights, nbr)
        if pair is None and exact:  # none among the likely ones: make sure of it
            pair = _best_pair(ids, where, weights, nbr)
        if pair is None:
            return
        a, b = pair
        where[a], where[b] = where[b], where[a]
        for c in {a, b, *nbr[a], *nbr[b]}:  # only these agents' messages per group changed
            weights[c] = _weights(c, where, nbr)


def _gain(a: str, b: str, where: dict[str, int], weights: dict[str, dict[int, float]],
          nbr: dict[str, dict[str, float]]) -> float:
    """Messages between groups that swapping ``a`` and ``b`` (of different groups) cuts."""
    ga, gb, wa, wb = where[a], where[b], weights[a], weights[b]
    return wa.get(gb, 0) - wa.get(ga, 0) + wb.get(ga, 0) - wb.get(gb, 0) - 2 * nbr[a].get(b, 0)


def _best_pair(ids: list[str], where: dict[str, int], weights: dict[str, dict[int, float]],
               nbr: dict[str, dict[str, float]]) -> tuple[str, str] | None:
    """The best swap of all (None if none cuts any): a swap that cuts messages moves at least one agent with a link
    out of its group, so ``a`` runs over those only."""
    best, pair = _TINY, None
    for a in ids:
        if len(weights[a]) > 1 or where[a] not in weights[a]:
            for b in ids:
                if where[b] != where[a] and (gain := _gain(a, b, where, weights, nbr)) > best:
                    best, pair = gain, (a, b)  # the first best pair in scenario order
    return pair


def _likely_pair(ids: list[str], where: dict[str, int], weights: dict[str, dict[int, float]],
                 nbr: dict[str, dict[str, float]]) -> tuple[str, str] | None:
    """The best swap among, for each pair of groups ``(g, h)``, the :data:`CANDIDATES` agents of ``g`` that would
    cut most by moving to ``h`` and those of ``h`` by moving to ``g``."""
    toward: dict[tuple[int, int], list[tuple[float, int, str]]] = {}  # (from, to): (gain of the move, order, agent)
    members: dict[int, list[str]] = {}
    for k, a in enumerate(ids):
        g, w = where[a], weights[a]
        members.setdefault(g, []).append(a)
        for h in w:
            if h != g:
                toward.setdefault((g, h), []).append((w[h] - w.get(g, 0), -k, a))
    best, pair = _TINY, None
    for (g, h), movers in sorted(toward.items()):
        ours = [a for _, _, a in heapq.nlargest(CANDIDATES, movers)]
        theirs = heapq.nlargest(CANDIDATES, members[h], key=lambda b: weights[b].get(g, 0) - weights[b].get(h, 0))
        for a in ours:
            for b in theirs:
                if (gain := _gain(a, b, where, weights, nbr)) > best:
                    best, pair = gain, (a, b)
    return pair


def _weights(a: str, where: dict[str, int], nbr: dict[str, dict[str, float]]) -> dict[int, float]:
    """Messages from ``a`` into each group it touches."""
    out: dict[int, float] = {}
    for b, w in nbr[a].items():
        out[where[b]] = out.get(where[b], 0) + w
    return out
