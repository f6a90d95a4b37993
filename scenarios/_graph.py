"""The ``[graph]`` table → :class:`~lftrack.agents.core.graph.Graph`, refusing what would be reinterpreted.

Followers are numbered ``1..N`` in a file (as in the paper) and ``0..N-1`` in :mod:`lftrack.agents.core.graph`.
Every follower number is an integer in ``1..N``, never a float (1.9 would truncate), a boolean (``True`` is an int
in Python) or a string; 0 and negative numbers are refused (index -1 would be the last follower). Sizes are checked
against the resource guard (:mod:`lftrack.scenarios._limits`) before anything is built.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lftrack.agents.core import graph as graphs
from lftrack.scenarios._limits import check_count
from lftrack.scenarios._validate import Table, is_integer

__all__ = ["parse_graph"]


def _edges(t: Table, n: int) -> list[tuple[int, int] | tuple[int, int, float]]:
    edges = t.raw("edges")
    if not isinstance(edges, list):
        raise t.error("edges", f"expected a list of [i, j] or [i, j, weight] (followers 1..{n}), got {edges!r}")
    check_count(t.source, t.key("edges"), "edges", len(edges))
    out: list[tuple[int, int] | tuple[int, int, float]] = []
    for k, e in enumerate(edges):
        key = f"edges[{k}]"
        if not isinstance(e, list) or len(e) not in (2, 3):
            raise t.error(key, f"expected [i, j] or [i, j, weight] (followers 1..{n}), got {e!r}")
        for v in e[:2]:
            if not is_integer(v) or not 1 <= v <= n:
                raise t.error(key, f"expected follower numbers 1..{n} (1-based integers), got {v!r} in {e!r}")
        if len(e) == 2:
            out.append((e[0] - 1, e[1] - 1))
            continue
        w = e[2]
        if isinstance(w, bool) or not isinstance(w, int | float) or not np.isfinite(w) or not w > 0:
            raise t.error(key, f"expected a weight that is a finite number > 0, got {w!r} in {e!r}")
        out.append((e[0] - 1, e[1] - 1, float(w)))
    return out


def _followers(t: Table, **kw: Any) -> int:
    n = t.get("followers", **kw)
    check_count(t.source, t.key("followers"), "followers", n)
    return n


def parse_graph(t: Table) -> graphs.Graph:
    """The graph of the ``[graph]`` table ``t`` (leader reachability is checked by the caller)."""
    t.refuse_unknown()
    try:
        if t.has("edges"):
            n = _followers(t, required=True)
            edges = _edges(t, n)
            b = t.numbers("leader_weights", length=n, minimum=0.0, required=True)
            return graphs.from_edges(n, edges, b)
        builder = t.get("builder", required=True)
        if builder == "grid":
            rows, cols = t.get("rows", required=True), t.get("cols", required=True)
            check_count(t.source, f"{t.key('rows')} x {t.key('cols')}", "followers", rows * cols)
            n = rows * cols
        else:
            n = _followers(t, required=True)
        leader_to = t.indices("leader_to", n, default=t.default("leader_to"))
        if builder == "grid":
            g = graphs.grid(rows, cols, leader_to)
        elif builder == "random":
            extra = t.get("extra_edges")
            check_count(t.source, t.key("extra_edges"), "edges", min(n - 1 + extra, n * (n - 1) // 2))
            g = graphs.random_connected(n, extra, t.get("seed"), leader_to)
        else:
            edges = {"complete": n * (n - 1) // 2}.get(builder, n)
            check_count(t.source, f"{t.key('followers')} ({builder})", "edges", edges)
            g = getattr(graphs, builder)(n, leader_to)
        if t.has("leader_weights"):
            g = graphs.Graph(g.A, t.numbers("leader_weights", length=g.n, minimum=0.0))
        return g
    except graphs.UnreachableLeaderError:
        raise
    except graphs.GraphError as exc:
        raise t.error("", str(exc)) from None
