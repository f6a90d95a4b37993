"""``graph.png``: the leader, the followers and the weights of a run's graph, laid out without networkx.

A cycle (the paper's ring) is drawn on a circle in cycle order; any other graph with a small spring layout
(Fruchterman–Reingold, deterministic: it starts from the circle). The leader is a black square, joined by dashed
arrows to the followers it talks to (``b_i > 0``); follower edges are grey, thicker for a larger ``a_ij``.
Weights are printed while there are few edges and they are not all 1.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ._draw import new_figure, save

__all__ = ["hops_from_leader", "layout", "plot_graph"]

_LABELS_UP_TO = 40  # nodes (names) and edges (weights)


def _cycle_order(n: int, edges: Sequence[tuple[int, int, float]]) -> list[int] | None:
    """The followers in cycle order when the graph is one cycle through all of them, else ``None``."""
    if n < 3 or len(edges) != n:
        return None
    nbrs: dict[int, list[int]] = {i: [] for i in range(n)}
    for i, j, _ in edges:
        nbrs[i].append(j)
        nbrs[j].append(i)
    if any(len(v) != 2 for v in nbrs.values()):
        return None
    order, prev = [0], -1
    while len(order) < n:
        nxt = next(j for j in nbrs[order[-1]] if j != prev)
        if nxt == 0:
            return None
        prev = order[-1]
        order.append(nxt)
    return order


def _spring(pos: np.ndarray, links: Sequence[tuple[int, int]], iterations: int = 300) -> np.ndarray:
    m = pos.shape[0]
    k = 1.0 / np.sqrt(m)
    a, b = (np.array([e[0] for e in links], dtype=int), np.array([e[1] for e in links], dtype=int))
    temp = 0.1
    for _ in range(iterations):
        delta = pos[:, None, :] - pos[None, :, :]
        dist = np.maximum(np.linalg.norm(delta, axis=2), 1e-3)
        disp = np.sum(delta / dist[..., None] * (k * k / dist)[..., None], axis=1)
        if a.size:
            d = pos[a] - pos[b]
            length = np.maximum(np.linalg.norm(d, axis=1), 1e-3)
            pull = d / length[:, None] * (length**2 / k)[:, None]
            np.add.at(disp, a, -pull)
            np.add.at(disp, b, pull)
        norm = np.maximum(np.linalg.norm(disp, axis=1), 1e-9)
        pos = pos + disp / norm[:, None] * np.minimum(norm, temp)[:, None]
        temp = max(temp * 0.985, 0.002)
    pos = pos - pos.mean(axis=0)
    return pos / max(float(np.abs(pos).max()), 1e-9)


def layout(n: int, edges: Sequence[tuple[int, int, float]], b: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """``(followers (n, 2), leader (2,))`` positions in about ``[-1.5, 1.5]^2`` (0-based ``edges``)."""
    order = _cycle_order(n, edges)
    angles = 2 * np.pi * np.arange(n) / max(n, 1) + np.pi / 2
    circle = np.column_stack([np.cos(angles), np.sin(angles)])
    linked = [i for i in range(n) if b[i] > 0]
    if order is not None or n <= 3:
        pos = np.empty((n, 2))
        pos[order if order is not None else list(range(n))] = circle
        centre = pos[linked].mean(axis=0) if linked else np.zeros(2)
        r = float(np.linalg.norm(centre))
        leader = np.zeros(2) if r < 0.2 else 1.5 * centre / r
        return pos, leader
    start = np.vstack([circle, [[0.0, 0.0]]])  # the leader is node n of the spring layout
    pos = _spring(start, [(i, j) for i, j, _ in edges] + [(n, i) for i in linked])
    return pos[:n], pos[n]


def hops_from_leader(n: int, edges: Sequence[tuple[int, int, float]], b: Sequence[float]) -> list[int | None]:
    """Per follower, the number of edges on a shortest path from the leader (``None``: unreachable)."""
    nbrs: dict[int, list[int]] = {i: [] for i in range(n)}
    for i, j, _ in edges:
        nbrs[i].append(j)
        nbrs[j].append(i)
    hops: list[int | None] = [1 if b[i] > 0 else None for i in range(n)]
    queue = deque(i for i in range(n) if b[i] > 0)
    while queue:
        i = queue.popleft()
        for j in nbrs[i]:
            if hops[j] is None:
                hops[j] = hops[i] + 1  # type: ignore[operator]
                queue.append(j)
    return hops


def plot_graph(graph: Mapping[str, Any], path: Path, *, title: str = "") -> Path:
    """Draw ``graph`` (``followers``, 1-based ``edges`` ``[i, j(, w)]``, ``leader_weights``) to ``path``."""
    n = int(graph["followers"])
    edges = [(int(e[0]) - 1, int(e[1]) - 1, float(e[2]) if len(e) > 2 else 1.0) for e in graph["edges"]]
    b = [float(v) for v in graph["leader_weights"]]
    pos, leader = layout(n, edges, b)
    many = n > _LABELS_UP_TO
    fig = new_figure((6.6, 6.6) if not many else (8.5, 8.5))
    ax = fig.subplots()
    wmax = max([w for *_, w in edges] + [1e-12])
    weighted = len({w for *_, w in edges} | {v for v in b if v > 0}) > 1
    for i, j, w in edges:
        ax.plot(*zip(pos[i], pos[j], strict=True), color="0.55", lw=0.6 + 2.0 * w / wmax, zorder=1)
        if weighted and len(edges) <= _LABELS_UP_TO:
            mid = 0.5 * (pos[i] + pos[j])
            ax.text(*mid, f"{w:g}", fontsize=7, ha="center", va="center", color="0.2",
                    bbox={"boxstyle": "round,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.8}, zorder=2)
    linked = [i for i in range(n) if b[i] > 0]
    for i in linked:
        ax.annotate("", xy=pos[i], xytext=leader, zorder=2,
                    arrowprops={"arrowstyle": "-|>", "ls": "--", "color": "black", "lw": 1.0, "shrinkA": 8,
                                "shrinkB": 7})
        if len(linked) <= _LABELS_UP_TO and weighted:
            mid = 0.5 * (pos[i] + leader)
            ax.text(*mid, f"b={b[i]:g}", fontsize=7, ha="center", va="center",
                    bbox={"boxstyle": "round,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.8}, zorder=2)
    size = 260 if not many else max(20.0, 6000.0 / n)
    ax.scatter(pos[:, 0], pos[:, 1], s=size, c="#9ecae1", edgecolors="#3182bd", linewidths=1.0, zorder=3)
    if not many:
        for i in range(n):
            ax.text(*pos[i], f"f{i + 1}", fontsize=8 if n <= 20 else 6, ha="center", va="center", zorder=4)
    ax.scatter(*leader, s=360, marker="s", c="black", zorder=3)
    ax.text(*leader, "L", color="white", fontsize=9, fontweight="bold", ha="center", va="center", zorder=4)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.margins(0.08)
    hops = [h for h in hops_from_leader(n, edges, b) if h is not None]
    weights = "weights printed" if weighted and len(edges) <= _LABELS_UP_TO else (
        "edge width ~ a_ij" if weighted else "every weight 1")
    head = f"{title}: " if title else ""
    ax.set_title(f"{head}{n} followers, {len(edges)} edges; the leader (L) talks to {len(linked)}\n"
                 f"farthest follower {max(hops, default=0)} hops from the leader; {weights}", fontsize=10)
    return save(fig, path)
