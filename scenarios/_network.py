"""A scenario's ``[network]`` table ↔ :class:`~lftrack.transport.faults.FaultModel`, with errors that name the key.

The loader parses the table once (:attr:`~lftrack.scenarios.Scenario.faults`); the model types live in
:mod:`lftrack.transport.faults`, which knows nothing of scenario files.

::

    [network]
    seed = 7
    [network.default]                 # every directed link
    delay = {kind = "constant", value = 0.01}   # or a number; uniform {low, high}; normal {mean, std};
    jitter = 0.002                              #    lognormal {median, sigma}
    loss = {kind = "bernoulli", p = 0.1}        # or a number; gilbert_elliott {p_gb, p_bg, loss_good, loss_bad}
    duplicate = 0.0
    [[network.link]]                  # overrides in order; src/dst may be "*"
    src = "leader"; dst = "f1"; loss = 0.3
    [[network.partition]]             # links = [[a, b], ...] (both ways unless directed = true) or groups
    start = 20.0; end = 30.0; links = [["leader", "f1"]]
    [[network.crash]]
    agent = "f3"; at = 20.0; restart = 25.0; resume = false
    [network.clock_offset]
    f2 = 0.05
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from itertools import pairwise
from typing import Any, TypeVar

from lftrack.scenarios._validate import ScenarioError, Table
from lftrack.transport.faults import (
    Bernoulli,
    Constant,
    Crash,
    Delay,
    FaultModel,
    GilbertElliott,
    LinkFaults,
    LinkRule,
    LogNormal,
    Loss,
    Normal,
    Partition,
    Uniform,
)

__all__ = ["network_spec", "parse_network"]

T = TypeVar("T")
_DELAYS: dict[str, tuple[type, tuple[str, ...]]] = {
    "constant": (Constant, ("value",)), "uniform": (Uniform, ("low", "high")),
    "normal": (Normal, ("mean", "std")), "lognormal": (LogNormal, ("median", "sigma"))}
_LOSSES: dict[str, tuple[type, tuple[str, ...]]] = {
    "bernoulli": (Bernoulli, ("p",)), "gilbert_elliott": (GilbertElliott, ("p_gb", "p_bg", "loss_good", "loss_bad"))}
_GE_DEFAULTS = {"loss_good": 0.0, "loss_bad": 1.0}


def _build(t: Table, name: str, make: Callable[[], T]) -> T:
    try:
        return make()
    except ScenarioError:
        raise
    except ValueError as exc:
        raise t.error(name, str(exc)) from None


def _law(t: Table, name: str, laws: Mapping[str, tuple[type, tuple[str, ...]]], bare: str) -> Any:
    """A ``{kind = ..., params}`` table, or a bare number meaning ``{kind = bare, <first param> = number}``."""
    if not isinstance(t.raw(name), Mapping):
        number = t.number(name)
        return _build(t, name, lambda: laws[bare][0](number))
    sub = t.table(name)
    kind = sub.string("kind", required=True, choices=laws)
    cls, params = laws[kind]
    sub.refuse_unknown({"kind", *params})
    defaults = _GE_DEFAULTS if kind == "gilbert_elliott" else {}
    args = {p: sub.number(p, defaults.get(p), required=p not in defaults) for p in params}
    return _build(sub, "", lambda: cls(**args))


def _link_fields(t: Table) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if t.has("delay"):
        out["delay"] = _law(t, "delay", _DELAYS, "constant")
    if t.has("loss"):
        out["loss"] = _law(t, "loss", _LOSSES, "bernoulli")
    for name in ("jitter", "duplicate"):
        if t.has(name):
            out[name] = t.get(name)
    return out


def _agent(t: Table, name: str, agents: list[str], *, wildcard: bool = False, value: Any = None) -> str:
    agent = t.raw(name, required=True) if value is None else value
    allowed = [*agents, "*"] if wildcard else agents
    if not isinstance(agent, str) or agent not in allowed:
        raise t.error(name, f"unknown agent {agent!r}; agents of this scenario: {allowed}")
    return agent


def _entries(top: Table, name: str) -> list[Table]:
    items = top.raw(name, [])
    if not isinstance(items, list):
        raise top.error(name, "expected an array of tables ([[network.{name}]])")
    return [Table(top.source, item, f"{top.key(name)}[{i}]") for i, item in enumerate(items)]


def _agent_list(t: Table, key: str, value: Any, agents: list[str], *, size: int | None,
                wildcard: bool) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or (size is not None and len(value) != size):
        shape = "[a, b]" if size == 2 else "a non-empty list of agents"
        raise t.error(key, f"expected {shape}, got {value!r}")
    return tuple(_agent(t, key, agents, wildcard=wildcard, value=a) for a in value)


def _partition(t: Table, agents: list[str]) -> Partition:
    t.refuse_unknown()
    start, end = t.get("start"), t.get("end")
    if end <= start:
        raise t.error("end", f"a partition window [start, end) needs end > start, got [{start}, {end})")
    if t.has("links") == t.has("groups"):
        raise t.error("links", "give either links = [[a, b], ...] or groups = [[...], [...]] (exactly one)")
    which = "links" if t.has("links") else "groups"
    value = t.raw(which)
    if not isinstance(value, list) or not value:
        raise t.error(which, f"expected a non-empty list of lists of agents, got {value!r}")
    directed = t.get("directed")
    lists = tuple(_agent_list(t, f"{which}[{i}]", v, agents, size=2 if which == "links" else None,
                              wildcard=which == "links") for i, v in enumerate(value))
    if which == "links":
        return Partition(start, end, links=lists, directed=directed)  # type: ignore[arg-type]
    return _build(t, "groups", lambda: Partition(start, end, groups=lists, directed=directed))


def _crash(t: Table, agents: list[str]) -> Crash:
    t.refuse_unknown()
    agent, at = _agent(t, "agent", agents), t.get("at")
    restart = t.get("restart")
    if restart is not None and restart <= at:
        raise t.error("restart", f"restart must come after the crash at {at}, got {restart}")
    return Crash(agent, at, restart, t.get("resume"))


def parse_network(spec: Mapping[str, Any], *, agents: Sequence[str], source: str) -> FaultModel:
    """Parse ``spec`` (the ``[network]`` table) for a run of ``agents``; ``{}`` is :meth:`FaultModel.none`.

    Raises :class:`ScenarioError` naming ``source`` and the key (``network.link[0].src``) and what is expected.
    """
    agents = list(agents)
    top = Table(source, spec, "network")
    top.refuse_unknown()
    seed = top.get("seed")
    default_t = top.table("default")
    default_t.refuse_unknown()
    default = _build(default_t, "", lambda: LinkFaults(**_link_fields(default_t)))
    rules = []
    for t in _entries(top, "link"):
        t.refuse_unknown()
        src, dst = (_agent(t, k, agents, wildcard=True) if t.has(k) else "*" for k in ("src", "dst"))
        rule = LinkRule(src, dst, **_link_fields(t))
        _build(t, "", lambda rule=rule: rule.apply(LinkFaults()))  # validates the overridden values
        rules.append(rule)
    offsets_t = top.table("clock_offset")
    offsets = {_agent(offsets_t, a, agents, value=a): offsets_t.get(a, required=True) for a in offsets_t.data}
    crashes = tuple(_crash(t, agents) for t in _entries(top, "crash"))
    for a in {c.agent for c in crashes}:
        times = sorted(((c.at, c.restart) for c in crashes if c.agent == a), key=lambda w: w[0])
        if any(prev[1] is None or prev[1] > nxt[0] for prev, nxt in pairwise(times)):
            raise top.error("crash", f"the crashes of {a!r} overlap: {times}")
    return FaultModel(default, tuple(rules), tuple(_partition(t, agents) for t in _entries(top, "partition")),
                      crashes, offsets, seed)


def _law_spec(law: Delay | Loss) -> dict[str, Any]:
    kind = next(k for k, (cls, _) in {**_DELAYS, **_LOSSES}.items() if isinstance(law, cls))
    return {"kind": kind, **asdict(law)}


def _fields_spec(values: Mapping[str, Any]) -> dict[str, Any]:
    return {k: _law_spec(v) if k in ("delay", "loss") else v for k, v in values.items() if v is not None}


def network_spec(model: FaultModel) -> dict[str, Any]:
    """The ``[network]`` table of ``model``, JSON/TOML-ready (round-trips through :func:`parse_network`)."""
    out: dict[str, Any] = {"default": _fields_spec(asdict(model.default) | {
        "delay": model.default.delay, "loss": model.default.loss})}
    if model.seed is not None:
        out["seed"] = model.seed
    if model.links:
        out["link"] = [{"src": r.src, "dst": r.dst, **_fields_spec(
            {"delay": r.delay, "jitter": r.jitter, "loss": r.loss, "duplicate": r.duplicate})} for r in model.links]
    if model.partitions:
        out["partition"] = [{"start": p.start, "end": p.end, "directed": p.directed,
                             **({"links": [list(x) for x in p.links]} if p.links else
                                {"groups": [list(g) for g in p.groups]})} for p in model.partitions]
    if model.crashes:
        out["crash"] = [{"agent": c.agent, "at": c.at, "resume": c.resume,
                         **({} if c.restart is None else {"restart": c.restart})} for c in model.crashes]
    if model.clock_offsets:
        out["clock_offset"] = dict(model.clock_offsets)
    return out

