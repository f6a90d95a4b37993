"""Scenario files (TOML) → a validated :class:`Scenario`.

A scenario names the algorithm, the follower graph (1-based follower numbers as in the paper), the
gains, the leader's input, the initial conditions (leader first, as the paper writes ``x(0)``), and the
settings of the reference simulator, the agent runtime and the network. See ``paper-first-order.toml``.
"""

from __future__ import annotations

import json
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lftrack.agents.core import graph as graphs
from lftrack.agents.core.algorithms import Algorithm, AlgorithmError, get_algorithm
from lftrack.agents.core.discrete import DEFAULT_DISCRETIZATION
from lftrack.agents.core.leader import LeaderModel
from lftrack.agents.core.params import Params, Remedy
from lftrack.agents.core.profiles import ProfileError, profile_from_spec
from lftrack.agents.core.reference import Problem
from lftrack.agents.runtime.guard import DEFAULT_MAX_FUTURE
from lftrack.scenarios import _schema
from lftrack.scenarios._graph import parse_graph
from lftrack.scenarios._limits import check_file_size, check_run_size
from lftrack.scenarios._network import parse_network
from lftrack.scenarios._validate import MAX_DEPTH, ScenarioError, Table, check_depth
from lftrack.transport.faults import FaultModel

__all__ = ["RuntimeSettings", "Scenario", "ScenarioError", "SimulationSettings", "load", "parse",
           "resolve", "shipped"]

SHIPPED_DIR = Path(__file__).parent
TOP_KEYS = {k.name for k in _schema.children("")}
BUILDERS = next(k for k in _schema.KEYS if k.path == "graph.builder").choices


@dataclass(frozen=True)
class SimulationSettings:
    """The reference simulator's settings (``[simulation]``; defaults as declared in the schema)."""

    dt: float = 1e-3
    method: str = "rk4"
    record_dt: float = 0.01


@dataclass(frozen=True)
class RuntimeSettings:
    """How agents tick: ``rate_hz`` for all, per-agent ``rates``, tick ``jitter`` (fraction of a period); what they
    accept: stamps at most ``max_future`` ahead of their clock, values within ``plausible`` (``None``: derived from
    the scenario, see :mod:`lftrack.agents.runtime.guard`).

    ``discretization``: the agents' (and the same-tick Euler reference's) step of the sgn terms,
    ``"explicit"`` (as printed) or ``"implicit"`` (:mod:`lftrack.agents.core.discrete`).
    """

    rate_hz: float = 100.0
    rates: dict[str, float] = field(default_factory=dict)
    jitter: float = 0.0
    speed: float = 1.0
    max_age: float | None = None  # opt-in: ignore a neighbour's value older than this (simulated s)
    discretization: str = DEFAULT_DISCRETIZATION
    max_future: float = DEFAULT_MAX_FUTURE  # simulated s a stamp may be ahead of the receiver's clock (+ offsets)
    plausible: float | None = None  # bound on |every exchanged value|; None ("auto"): derived from the scenario

    def rate_of(self, agent: str) -> float:
        return self.rates.get(agent, self.rate_hz)


@dataclass(frozen=True)
class Scenario:
    name: str
    source: str
    description: str
    algorithm: Algorithm
    graph: graphs.Graph
    params: Params
    leader: LeaderModel
    x_init: np.ndarray  # (N, dim)
    v_init: np.ndarray | None
    duration: float
    simulation: SimulationSettings
    runtime: RuntimeSettings
    faults: FaultModel  # the [network] table, parsed once at load (FaultModel.none() when absent)
    assumed: dict[str, Any]  # values the paper leaves open, as stated by the file
    raw: dict[str, Any]  # the file as parsed, for the run record

    @property
    def dim(self) -> int:
        return self.leader.dim

    @property
    def agent_ids(self) -> list[str]:
        return ["leader", *self.graph.ids]

    def problem(self) -> Problem:
        return Problem(self.graph, self.algorithm, self.params, self.leader, self.x_init, self.v_init)


def shipped() -> dict[str, Path]:
    """Scenarios that ship with lftrack, by name."""
    return {p.stem: p for p in sorted(SHIPPED_DIR.glob("*.toml"))}


def resolve(name_or_path: str | Path) -> Path:
    """A path to an existing file, or the name of a shipped scenario."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    known = shipped()
    if str(name_or_path) in known:
        return known[str(name_or_path)]
    raise ScenarioError(str(name_or_path), "<file>",
                        f"no such file and no shipped scenario by that name; shipped: {sorted(known)}")


def load(name_or_path: str | Path) -> Scenario:
    """A scenario from a TOML file (or a ``.json`` file holding the same table), or a shipped name."""
    path = resolve(name_or_path)
    try:
        check_file_size(str(path), path.stat().st_size)
        text = path.read_text(encoding="utf-8")
        data = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(str(path), "<syntax>", f"not valid TOML: {exc}") from None
    except json.JSONDecodeError as exc:
        raise ScenarioError(str(path), "<syntax>", f"not valid JSON: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(str(path), "<file>", f"cannot read: {exc}") from None
    except RecursionError:
        raise ScenarioError(str(path), _deepest_key(text), f"nested more than {MAX_DEPTH} levels deep; no "
                            "scenario key needs that (see docs/scenarios.md)") from None
    return parse(data, str(path))


def _deepest_key(text: str) -> str:
    """Where a file too deeply nested for the TOML/JSON parser goes past :data:`MAX_DEPTH`: ``KEY (line N)``."""
    depth = 0
    for pos, ch in enumerate(text):
        depth += (ch in "[{") - (ch in "]}")
        if depth > MAX_DEPTH + 1:
            keys = re.findall(r"""["']?([A-Za-z0-9_.-]+)["']?\s*[=:]""", text[:pos])
            return f"{keys[-1] if keys else '<top level>'} (line {text.count(chr(10), 0, pos) + 1})"
    return "<top level>"


def parse(data: dict[str, Any], source: str = "<scenario>") -> Scenario:
    check_depth(source, data)
    top = Table(source, data)
    top.refuse_unknown()
    try:
        algorithm = get_algorithm(top.get("algorithm"))
    except AlgorithmError as exc:
        raise top.error("algorithm", str(exc)) from None
    dim = top.get("dim")
    if dim > 3:
        raise top.error("dim", f"positions have 1, 2 or 3 components, got {dim}")
    graph = parse_graph(top.table("graph", required=True))
    n = graph.n
    leader_t = top.table("leader", required=True)
    leader_t.refuse_unknown()
    profiles = _profiles(leader_t, dim)
    initial = top.table("initial", required=True)
    initial.refuse_unknown()
    x = _initial(initial, "x", n, dim)
    v = _initial(initial, "v", n, dim) if algorithm.order == 2 or initial.has("v") else None
    if algorithm.order == 2 and v is None:
        raise initial.error("v", "second-order algorithms need initial velocities (leader first)")
    leader = LeaderModel.build(algorithm.order, profiles, x[0], None if v is None else v[0])
    try:
        graph.require_reachable()
    except graphs.UnreachableLeaderError as exc:
        raise ScenarioError(source, "graph", str(exc)) from None
    faults = parse_network(top.raw("network", {}), agents=["leader", *graph.ids], source=source)
    scenario = Scenario(
        name=top.get("name", default=Path(source).stem),
        source=source,
        description=top.get("description"),
        algorithm=algorithm,
        graph=graph,
        params=_params(top.table("params"), n, algorithm),
        leader=leader,
        x_init=x[1:],
        v_init=None if v is None else v[1:],
        duration=top.get("duration"),
        simulation=_simulation(top.table("simulation")),
        runtime=_runtime(top.table("runtime"), graph.ids),
        faults=faults,
        assumed=_assumed(top.table("assumed")),
        raw=data,
    )
    check_run_size(scenario)
    return scenario


def _assumed(t: Table) -> dict[str, Any]:
    return {name: t.raw(name) for name in t.data}


def _profiles(t: Table, dim: int) -> list:
    spec = t.raw("input", required=True)
    specs = spec if isinstance(spec, list) else [spec]
    if len(specs) != dim:
        raise t.error("input", f"expected {dim} input profile(s), one per position component, got {len(specs)}")
    try:
        return [profile_from_spec(s, t.key(f"input[{k}]") if dim > 1 else t.key("input"))
                for k, s in enumerate(specs)]
    except ProfileError as exc:
        raise ScenarioError(t.source, "leader.input", str(exc)) from None


def _initial(t: Table, name: str, n: int, dim: int) -> np.ndarray:
    arr = t.numbers(name, length=n + 1, required=True)
    if arr.ndim == 1 and dim == 1:
        return arr.reshape(n + 1, 1)
    if arr.shape != (n + 1, dim):
        raise t.error(name, f"expected {n + 1} entries (leader first) of {dim} components, got shape {arr.shape}")
    return arr


def _params(t: Table, n: int, algorithm: Algorithm) -> Params:
    t.refuse_unknown(extra=algorithm.parameters)
    tau: Any = (t.numbers("tau", length=n, minimum=0.0) if isinstance(t.raw("tau"), list)
                else t.number("tau", t.default("tau"), positive=True))
    if isinstance(tau, np.ndarray) and np.any(tau <= 0):
        raise t.error("tau", f"every tau_i must be > 0, got {tau.tolist()}")
    remedy_t = t.table("remedy")
    remedy_t.refuse_unknown()
    try:
        remedy = Remedy(remedy_t.get("kind"), remedy_t.get("width"), remedy_t.get("leak"))
    except ValueError as exc:
        raise remedy_t.error("", str(exc)) from None
    return Params(k1=t.get("k1"), k2=t.get("k2"), l=t.get("l"), c=t.get("c"), tau=tau, d0=t.get("d0"), remedy=remedy,
                  extra={k: t.get(k, default=default) for k, default in algorithm.parameters.items()})


def _simulation(t: Table) -> SimulationSettings:
    t.refuse_unknown()
    return SimulationSettings(t.get("dt"), t.get("method"), t.get("record_dt"))


def _runtime(t: Table, ids: list[str]) -> RuntimeSettings:
    t.refuse_unknown()
    rates_t = t.table("rates")
    rates_t.refuse_unknown({"leader", *ids})
    rates = {k: rates_t.get(k, required=True) for k in rates_t.data}
    jitter = t.get("jitter")
    if jitter >= 1:
        raise t.error("jitter", f"tick jitter is a fraction of the period in [0, 1), got {jitter}")
    plausible = t.raw("plausible", "auto")
    if isinstance(plausible, str):
        if plausible != "auto":
            raise t.error("plausible", 'expected a number > 0 (the largest |value| an agent accepts) or "auto", '
                          f"got {plausible!r}")
        plausible = None
    else:
        plausible = t.number("plausible", positive=True)
    return RuntimeSettings(t.get("rate_hz"), rates, jitter, t.get("speed"), t.get("max_age"), t.get("discretization"),
                           t.get("max_future"), plausible)
