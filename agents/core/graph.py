"""Follower graphs, leader weights and the matrices of the paper's analysis.

The follower graph is undirected with adjacency ``A`` (``a_ij = a_ji >= 0``), Laplacian ``L``;
the leader (vertex 0) talks to follower ``i`` with weight ``b_i`` (``B = diag(b)``).
The proofs use ``H1 = l B + L`` and ``H2 = B + L``, positive stable iff the leader is globally
reachable (the paper's Lemma ``H-notation``).

Followers are indexed ``0 .. N-1`` here and named ``f1 .. fN`` on the network.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

__all__ = [
    "Graph",
    "GraphError",
    "UnreachableLeaderError",
    "complete",
    "follower_ids",
    "from_edges",
    "grid",
    "line",
    "random_connected",
    "ring",
    "star",
]

Edge = tuple[int, int] | tuple[int, int, float]


class GraphError(ValueError):
    """A graph description is malformed (bad index, self loop, negative weight, wrong length)."""


class UnreachableLeaderError(GraphError):
    """The leader is not globally reachable: the paper's theorems do not apply."""

    def __init__(self, unreachable: Sequence[int]) -> None:
        self.unreachable = list(unreachable)
        names = ", ".join(follower_ids(max(unreachable) + 1)[i] for i in unreachable)
        super().__init__(
            f"the leader is not globally reachable: no path from the leader to {names}; "
            "connect them to a follower that is reachable, or give one of them a leader weight b_i > 0"
        )


def follower_ids(n: int) -> list[str]:
    """Network names of ``n`` followers: ``['f1', ..., 'fn']``."""
    return [f"f{i + 1}" for i in range(n)]


@dataclass(frozen=True)
class Graph:
    """An undirected follower graph plus leader weights.

    Attributes
    ----------
    A : scipy.sparse.csr_array, shape (N, N)
        Symmetric adjacency with zero diagonal.
    b : ndarray, shape (N,)
        Leader weights ``b_i >= 0``.
    """

    A: sp.csr_array
    b: np.ndarray

    @property
    def n(self) -> int:
        return self.b.shape[0]

    @property
    def ids(self) -> list[str]:
        return follower_ids(self.n)

    @property
    def edges(self) -> list[tuple[int, int, float]]:
        """Undirected edges ``(i, j, a_ij)`` with ``i < j``."""
        coo = sp.triu(self.A, k=1).tocoo()
        return sorted((int(i), int(j), float(w)) for i, j, w in zip(coo.row, coo.col, coo.data, strict=True))

    def neighbours(self, i: int) -> dict[int, float]:
        """Follower neighbours of follower ``i`` with their weights ``a_ij``."""
        row = self.A[[i], :].tocoo()
        return {int(j): float(w) for j, w in zip(row.col, row.data, strict=True)}

    def laplacian(self) -> sp.csr_array:
        """``L = diag(A 1) - A`` (sparse)."""
        deg = np.asarray(self.A.sum(axis=1)).ravel()
        return sp.csr_array(sp.diags_array(deg) - self.A)

    def H(self, l: float = 1.0) -> np.ndarray:
        """``l B + L`` as a dense array (``H1`` with the observer gain ``l``, ``H2`` with ``l = 1``)."""
        return self.laplacian().toarray() + l * np.diag(self.b)

    def unreachable(self) -> list[int]:
        """Followers with no path from the leader (breadth-first search from the followers with b_i > 0)."""
        n = self.n
        # one extra vertex n stands for the leader, linked to every follower with b_i > 0
        linked = np.flatnonzero(self.b > 0)
        extra = sp.csr_array((np.ones(linked.size), (np.full(linked.size, n), linked)), shape=(n + 1, n + 1))
        full = sp.block_diag((self.A, sp.csr_array((1, 1)))).tocsr() + extra
        seen = csgraph.breadth_first_order(full, n, directed=True, return_predecessors=False)
        mask = np.ones(n, dtype=bool)
        mask[seen[seen < n]] = False
        return [int(i) for i in np.flatnonzero(mask)]

    def require_reachable(self) -> Graph:
        """Return ``self``, or raise :class:`UnreachableLeaderError` naming the unreachable followers."""
        missing = self.unreachable()
        if missing:
            raise UnreachableLeaderError(missing)
        return self


def from_edges(n: int, edges: Sequence[Edge], b: Sequence[float] | np.ndarray) -> Graph:
    """Build a graph of ``n`` followers from ``(i, j[, weight])`` pairs (0-based) and leader weights."""
    if n < 1:
        raise GraphError(f"need at least one follower, got n = {n}")
    b_arr = np.asarray(b, dtype=float)
    if b_arr.shape != (n,):
        raise GraphError(f"leader weights b must have {n} entries (one per follower), got {b_arr.size}")
    if not np.all(np.isfinite(b_arr)) or np.any(b_arr < 0):
        raise GraphError(f"leader weights b must be finite and >= 0, got {b_arr.tolist()}")
    rows, cols, vals = [], [], []
    seen: set[tuple[int, int]] = set()
    for edge in edges:
        if len(edge) not in (2, 3):
            raise GraphError(f"an edge is [i, j] or [i, j, weight], got {list(edge)}")
        i, j = int(edge[0]), int(edge[1])
        w = float(edge[2]) if len(edge) == 3 else 1.0
        if not (0 <= i < n and 0 <= j < n):
            raise GraphError(f"edge {list(edge)} names a follower outside 0..{n - 1}")
        if i == j:
            raise GraphError(f"edge {list(edge)} is a self loop; a follower is not its own neighbour")
        if not np.isfinite(w) or w <= 0:
            raise GraphError(f"edge {list(edge)} has weight {w}; weights must be finite and > 0")
        key = (min(i, j), max(i, j))
        if key in seen:
            raise GraphError(f"edge {list(edge)} is listed twice")
        seen.add(key)
        rows += [i, j]
        cols += [j, i]
        vals += [w, w]
    A = sp.csr_array((vals, (rows, cols)), shape=(n, n), dtype=float)
    A.sort_indices()
    return Graph(A=A, b=b_arr)


def _leader_at(n: int, leader_to: Sequence[int] | None, weight: float = 1.0) -> np.ndarray:
    b = np.zeros(n)
    b[list(leader_to if leader_to is not None else [0])] = weight
    return b


def ring(n: int, leader_to: Sequence[int] | None = None) -> Graph:
    """Cycle ``0-1-...-(n-1)-0`` (the paper's Section 5 graph for ``n = 5``); leader at follower 0."""
    edges = [(i, (i + 1) % n) for i in range(n)] if n > 2 else [(i, i + 1) for i in range(n - 1)]
    return from_edges(n, edges, _leader_at(n, leader_to))


def line(n: int, leader_to: Sequence[int] | None = None) -> Graph:
    """Path ``0-1-...-(n-1)``; leader at follower 0 by default."""
    return from_edges(n, [(i, i + 1) for i in range(n - 1)], _leader_at(n, leader_to))


def star(n: int, leader_to: Sequence[int] | None = None) -> Graph:
    """Hub follower 0 linked to every other follower."""
    return from_edges(n, [(0, i) for i in range(1, n)], _leader_at(n, leader_to))


def complete(n: int, leader_to: Sequence[int] | None = None) -> Graph:
    """Every pair of followers linked."""
    return from_edges(n, [(i, j) for i in range(n) for j in range(i + 1, n)], _leader_at(n, leader_to))


def grid(rows: int, cols: int, leader_to: Sequence[int] | None = None) -> Graph:
    """``rows x cols`` lattice, follower ``r * cols + c``."""
    n = rows * cols
    edges = [(r * cols + c, r * cols + c + 1) for r in range(rows) for c in range(cols - 1)]
    edges += [(r * cols + c, (r + 1) * cols + c) for r in range(rows - 1) for c in range(cols)]
    return from_edges(n, edges, _leader_at(n, leader_to))


def random_connected(
    n: int, extra_edges: int, seed: int, leader_to: Sequence[int] | None = None
) -> Graph:
    """A random spanning tree plus ``extra_edges`` distinct random chords, from ``seed``.

    Average degree is ``2 (n - 1 + extra_edges) / n``: sparse for ``extra_edges = O(n)``.
    """
    rng = np.random.default_rng(seed)
    order = rng.permutation(n)
    parents = [int(order[rng.integers(0, k)]) for k in range(1, n)]
    edges = {(min(int(a), p), max(int(a), p)) for a, p in zip(order[1:], parents, strict=True)}
    max_edges = n * (n - 1) // 2
    target = min(len(edges) + max(extra_edges, 0), max_edges)
    while len(edges) < target:
        i, j = (int(v) for v in rng.integers(0, n, size=2))
        if i != j:
            edges.add((min(i, j), max(i, j)))
    return from_edges(n, sorted(edges), _leader_at(n, leader_to))
