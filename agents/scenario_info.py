"""``lftrack scenarios`` and ``lftrack check``: what ships, and what a scenario file says, in plain text."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from lftrack.agents.analysis.graph_figure import hops_from_leader
from lftrack.agents.core.profiles import profile_to_spec
from lftrack.agents.runtime.guard import guard_for
from lftrack.scenarios import Scenario, ScenarioError, load, network_spec, shipped

__all__ = ["check_text", "shipped_lines"]


def shipped_lines() -> list[str]:
    """One line per shipped scenario: name, algorithm, followers, dim, duration, description."""
    lines = []
    scenarios = shipped()
    width = max(map(len, scenarios), default=0)
    for name, path in scenarios.items():
        try:
            sc = load(path)
        except ScenarioError as exc:  # a broken shipped file is a bug, but the list still shows the others
            lines.append(f"{name:<{width}}  (does not load: {exc})")
            continue
        lines.append(f"{name:<{width}}  {sc.algorithm.name}, {sc.graph.n} followers, dim {sc.dim}, "
                     f"{sc.duration:g} s: {sc.description}")
    return lines


def _profile(spec: Mapping[str, Any]) -> str:
    if spec.get("kind") == "sum":
        return " + ".join(_profile(t) for t in spec["terms"])
    args = ", ".join(f"{k}={v:g}" for k, v in spec.items() if k != "kind" and isinstance(v, int | float))
    return f"{spec.get('kind')}({args})"


def _graph_lines(sc: Scenario) -> list[str]:
    g = sc.graph
    edges = g.edges
    linked = [f"{fid} (b = {g.b[i]:g})" for i, fid in enumerate(g.ids) if g.b[i] > 0]
    hops = [h for h in hops_from_leader(g.n, edges, g.b.tolist()) if h is not None]
    weights = sorted({w for *_, w in edges})
    degree = np.asarray(g.A.sum(axis=1)).ravel() if g.n else np.zeros(0)
    h1 = float(np.min(np.linalg.eigvalsh(g.H(sc.params.l))))
    shown = ", ".join(linked[:6]) + (f", ... ({len(linked)} in all)" if len(linked) > 6 else "")
    return [f"graph         {g.n} followers, {len(edges)} undirected edges, weights "
            f"{', '.join(f'{w:g}' for w in weights[:5]) or '-'}; degree {degree.min():g}..{degree.max():g}",
            f"leader        talks to {shown}",
            f"reachability  every follower reaches the leader, the farthest in {max(hops, default=0)} hops; "
            f"H1 = l B + L has smallest eigenvalue {h1:.3g} (> 0: the theorems apply)"]


def _network_lines(sc: Scenario) -> list[str]:
    from lftrack.agents.analysis.faults import describe_model

    if sc.faults.is_none:
        return ["network       none: a clean network ([network] absent or empty)"]
    return ["network       [network] faults, applied by --virtual runs (and real runs, except crashes):",
            *(f"                {line[2:]}" for line in describe_model(network_spec(sc.faults)))]


def _text(value: Any) -> str:
    return value if isinstance(value, str) else repr(value)


def check_text(sc: Scenario) -> str:
    """The summary ``lftrack check`` prints for a scenario that loaded (the loader has validated it)."""
    alg, p, sim, rt = sc.algorithm, sc.params, sc.simulation, sc.runtime
    guard = guard_for(sc)
    rates = sorted({rt.rate_of(a) for a in sc.agent_ids})
    inputs = [_profile(profile_to_spec(pr)) for pr in sc.leader.profiles]
    t = np.linspace(0.0, sc.duration, 4001)
    w = float(np.max(np.abs(np.stack([pr.rate(t) for pr in sc.leader.profiles]))))
    gains = f"k1 {p.k1:g}, k2 {p.k2:g}, l {p.l:g}, c {p.c:g}, tau {np.ravel(p.tau).tolist()}, d0 {p.d0:g}"
    gains += "".join(f", {k} {v:g}" for k, v in p.extra.items())
    remedy = "none (the equations as printed)" if p.remedy.kind == "none" else (
        f"{p.remedy.kind} (width {p.remedy.width:g}, leak {p.remedy.leak:g})")
    lines = [f"{sc.name}: OK ({sc.source})", *([f"              {sc.description}"] if sc.description else []),
             f"algorithm     {alg.name} (order {alg.order}){': ' + alg.summary if alg.summary else ''}",
             *_graph_lines(sc),
             f"leader input  {'; '.join(inputs)}" + (" (one per component)" if sc.dim > 1 else ""),
             f"              sup |du0/dt| over the run ~ {w:.3g} (the bound w of the paper's assumption)",
             f"initial       x(0) of the leader {np.round(sc.leader.x0, 4).tolist()}, followers given for "
             f"{sc.x_init.shape[0]}" + ("" if sc.v_init is None else ", and v(0)"),
             f"params        {gains}",
             f"remedy        {remedy}",
             f"dim, duration {sc.dim}, {sc.duration:g} s",
             f"simulation    {sim.method}, dt {sim.dt:g} s, recorded every {sim.record_dt:g} s (lftrack simulate)",
             f"runtime       agents at {', '.join(f'{r:g}' for r in rates)} Hz, jitter {rt.jitter:g}, speed "
             f"{rt.speed:g}, max_age {'none' if rt.max_age is None else f'{rt.max_age:g} s'}",
             f"accepts       stamps at most {guard.max_future:g} s ahead (max_future), values within "
             f"+-{guard.bound:.3g} (plausible{' auto' if rt.plausible is None else ''}); beyond: refused, counted",
             *_network_lines(sc)]
    if sc.assumed:
        width = max(map(len, sc.assumed))
        lines += ["what the paper leaves open, as this file states it ([assumed]):"]
        lines += [f"  {k:<{width}}  {_text(v)}" for k, v in sc.assumed.items()]
    else:
        lines += ["what the paper leaves open: nothing stated ([assumed] is absent; list there every value you chose "
                  "that the paper does not give)"]
    return "\n".join(lines)
