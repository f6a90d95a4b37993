"""The scenario file's keys, declared once: the loader reads types, limits and defaults from here, refuses every key
not declared, and ``python -m lftrack.scenarios.reference`` writes ``docs/scenarios.md`` from the same entries.

A path names a key from the top of the file: ``runtime.rate_hz``; ``[]`` stands for every table of an array of
tables (``network.link[].src``); ``*`` for any name the loader checks itself (agent ids, an algorithm's own
parameters). The contents of delay and loss laws, leader input profiles and algorithm parameters are declared where
they are implemented (:mod:`lftrack.scenarios._network`, :mod:`lftrack.agents.core.profiles`, the algorithm
registry) and documented from there.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from lftrack.agents.core.discrete import DEFAULT_DISCRETIZATION, DISCRETIZATIONS
from lftrack.agents.core.params import REMEDIES
from lftrack.agents.core.reference import METHODS
from lftrack.agents.runtime.guard import DEFAULT_MAX_FUTURE, PLAUSIBLE_FACTOR

__all__ = ["KEYS", "REQUIRED", "SCALARS", "Key", "SchemaError", "children", "is_table", "lookup", "normalise"]


class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


REQUIRED: Any = _Required()
"""The default of a key every file must give."""

SCALARS = ("string", "number", "integer", "bool")
"""Kinds :meth:`lftrack.scenarios._validate.Table.get` reads by itself; other kinds are read by the loader."""


class SchemaError(LookupError):
    """The loader read a key this schema does not declare: a bug in lftrack (declare it here)."""


@dataclass(frozen=True)
class Key:
    """One key of a scenario file."""

    path: str
    kind: str  # string | number | integer | bool | numbers | table | tables | law | profile | any | ...
    doc: str
    default: Any = None  # REQUIRED, a value, or None: optional without a default (the feature is off)
    minimum: float | None = None
    positive: bool = False
    choices: tuple[str, ...] | None = None
    default_doc: str | None = None  # how the documentation states a computed default

    @property
    def name(self) -> str:
        return self.path.rpartition(".")[2]

    @property
    def parent(self) -> str:
        return self.path.rpartition(".")[0]

    def type_text(self) -> str:
        """The type as the documentation states it (``number > 0``, ``string, one of ...``)."""
        text = _KIND_TEXT.get(self.kind, self.kind)
        limit = " > 0" if self.positive else "" if self.minimum is None else f" >= {self.minimum:g}"
        if self.kind == "number or numbers":
            text = f"number{limit}, or a list of one per follower"
        elif self.kind == "number or auto":
            text = f'number{limit}, or `"auto"`'
        else:
            text += limit
        if self.choices:
            text += ", one of " + ", ".join(f"`{c}`" for c in self.choices)
        return text


_KIND_TEXT = {"numbers": "list of numbers", "tables": "array of tables", "law": "law or number",
              "profile": "profile table, or a list of them (one per component)", "any": "any value",
              "edges": "list of [i, j] or [i, j, weight]", "followers": "list of follower numbers",
              "agent": "agent id", "agent or *": "agent id or `*`", "agent lists": "list of lists of agent ids"}

_BUILDERS = ("ring", "line", "star", "complete", "grid", "random")


def _link(prefix: str) -> tuple[Key, ...]:
    return (Key(f"{prefix}.delay", "law", "delay of every message: a number (constant, s) or a delay law table"),
            Key(f"{prefix}.jitter", "number", "extra delay, uniform in [-jitter, +jitter] s (the sum is clipped at "
                "0; copies reorder)", minimum=0.0),
            Key(f"{prefix}.loss", "law", "loss: a number (Bernoulli probability) or a loss law table"),
            Key(f"{prefix}.duplicate", "number", "probability of sending a second copy (with its own delay)",
                minimum=0.0))


KEYS: tuple[Key, ...] = (
    Key("name", "string", "the scenario's name in run directories and reports",
        default_doc="the file name without extension"),
    Key("description", "string", "one line on what the scenario is", ""),
    Key("algorithm", "string", "a built-in algorithm, an entry point of `lftrack.algorithms`, or `module:NAME` "
        "(imports the module: trust the file as code)", REQUIRED),
    Key("duration", "number", "simulated seconds of a run", 60.0, positive=True),
    Key("dim", "integer", "components of every position (1, 2 or 3)", 1, minimum=1),
    Key("graph", "table", "the follower graph (undirected) and the leader weights b_i", REQUIRED),
    Key("graph.followers", "integer", "number of followers N (named f1..fN); required with `edges` and every "
        "builder but `grid`", minimum=1),
    Key("graph.edges", "edges", "undirected edges between followers numbered 1..N (integers), weight 1 unless "
        "given (a number > 0); instead of `builder`"),
    Key("graph.builder", "string", "a generated graph instead of `edges`", choices=_BUILDERS),
    Key("graph.leader_weights", "numbers", "b_i >= 0 per follower (N entries); required with `edges`; with a "
        "builder they replace `leader_to`", minimum=0.0),
    Key("graph.leader_to", "followers", "followers (1..N, integers) the leader talks to with b_i = 1 (builders)", [1]),
    Key("graph.rows", "integer", "rows of a `grid` (follower r * cols + c + 1)", minimum=1),
    Key("graph.cols", "integer", "columns of a `grid`", minimum=1),
    Key("graph.extra_edges", "integer", "`random`: chords added to a random spanning tree", 0, minimum=0),
    Key("graph.seed", "integer", "`random`: seed of the graph", 0, minimum=0),
    Key("params", "table", "gains of the algorithm (the paper's names)"),
    Key("params.k1", "number", "controller (position) gain", 1.0, positive=True),
    Key("params.k2", "number", "velocity gain (second-order algorithms)", 2.0, positive=True),
    Key("params.l", "number", "observer gain l", 1.0, positive=True),
    Key("params.c", "number", "observer gain c", 0.5, positive=True),
    Key("params.tau", "number or numbers", "adaptation rate tau_i of d_i' = tau_i |s_i|", 1.0, positive=True),
    Key("params.d0", "number", "initial adaptive gain d_i(0)", 0.0, minimum=0.0),
    Key("params.*", "number", "an algorithm's own parameter (see the algorithms below), default its declared value"),
    Key("params.remedy", "table", "opt-in fix for the discrete-time growth of d_i (off unless given)"),
    Key("params.remedy.kind", "string", "`dead_zone`: adapt only while |s_i| > width; `leakage`: d_i' = tau_i "
        "(|s_i| - leak d_i); `boundary_layer`: sgn(s) -> sat(s / width)", "none", choices=REMEDIES),
    Key("params.remedy.width", "number", "dead-zone half width or boundary-layer width (> 0 for those)", 0.0,
        minimum=0.0),
    Key("params.remedy.leak", "number", "leakage rate (> 0 for `leakage`)", 0.0, minimum=0.0),
    Key("leader", "table", "the leader", REQUIRED),
    Key("leader.input", "profile", "the leader's input u0(t): one profile, or a list of `dim` profiles", REQUIRED),
    Key("initial", "table", "initial conditions, the leader first (as the paper writes x(0))", REQUIRED),
    Key("initial.x", "numbers", "N + 1 positions (each a list of `dim` numbers when dim > 1)", REQUIRED),
    Key("initial.v", "numbers", "N + 1 velocities; required by second-order algorithms"),
    Key("simulation", "table", "the reference simulator (`lftrack simulate`, the ideal graph)"),
    Key("simulation.dt", "number", "fixed step, s", 1e-3, positive=True),
    Key("simulation.method", "string", "integrator", "rk4", choices=METHODS),
    Key("simulation.record_dt", "number", "sampling of the time series (every run), s", 0.01, positive=True),
    Key("runtime", "table", "how agents tick, and what they accept"),
    Key("runtime.rate_hz", "number", "tick rate of every agent", 100.0, positive=True),
    Key("runtime.rates", "table", "per-agent tick rates, by agent id (`leader`, `f1`, ...)"),
    Key("runtime.rates.*", "number", "tick rate of that agent, Hz", positive=True),
    Key("runtime.jitter", "number", "tick jitter, a fraction of the period in [0, 1)", 0.0, minimum=0.0),
    Key("runtime.speed", "number", "simulated seconds per wall second (real runs)", 1.0, positive=True),
    Key("runtime.max_age", "number", "drop a neighbour's value older than this (simulated s); off unless given",
        positive=True),
    Key("runtime.discretization", "string", "how agents and the ideal run at the same tick step the sgn terms: "
        "`implicit` (proximal, no chattering, d_i settles) or `explicit` (as printed)", DEFAULT_DISCRETIZATION,
        choices=DISCRETIZATIONS),
    Key("runtime.max_future", "number", "refuse a message stamped more than this ahead of the receiver's clock "
        "(simulated s; the spread of `network.clock_offset` is added), counted as `future`: one message stamped "
        "far ahead would otherwise make every genuine one look stale", DEFAULT_MAX_FUTURE, positive=True),
    Key("runtime.plausible", "number or auto", "refuse a message carrying a value beyond +-this (any field, any "
        "component), counted as `implausible`, so that one packet cannot make an agent diverge; `\"auto\"`: "
        f"{PLAUSIBLE_FACTOR:g} x (largest initial position or velocity + the leader's reach over the run)", "auto",
        positive=True),
    Key("network", "table", "faults: delay, loss, duplication per directed link, partitions, crashes, clock offsets; "
        "a clean network unless given"),
    Key("network.seed", "integer", "the scenario's own seed, mixed into the run's", minimum=0),
    Key("network.default", "table", "faults of every directed link"),
    *_link("network.default"),
    Key("network.link", "tables", "overrides of matching links, applied in order"),
    Key("network.link[].src", "agent or *", "sender", "*"),
    Key("network.link[].dst", "agent or *", "receiver", "*"),
    *_link("network.link[]"),
    Key("network.partition", "tables", "windows [start, end) in which links are cut"),
    Key("network.partition[].start", "number", "start of the window, s", REQUIRED, minimum=0.0),
    Key("network.partition[].end", "number", "end of the window, s (> start)", REQUIRED),
    Key("network.partition[].links", "agent lists", "the cut links, [[a, b], ...] (`*` allowed); or `groups`"),
    Key("network.partition[].groups", "agent lists", "cut every link between different groups; or `links`"),
    Key("network.partition[].directed", "bool", "cut only a -> b (default: both ways)", False),
    Key("network.crash", "tables", "an agent stops (virtual runs; crash real agents with docker or netns)"),
    Key("network.crash[].agent", "agent", "the agent", REQUIRED),
    Key("network.crash[].at", "number", "when it crashes, s", REQUIRED, minimum=0.0),
    Key("network.crash[].restart", "number", "when it comes back, s (> at); never unless given"),
    Key("network.crash[].resume", "bool", "come back with the state it had (default: a fresh state)", False),
    Key("network.clock_offset", "table", "per agent, its clock's offset from true time, s"),
    Key("network.clock_offset.*", "number", "offset of that agent's clock, s"),
    Key("assumed", "table", "what the paper leaves open and this file chose, by name: printed in every report"),
    Key("assumed.*", "any", "a note on a parameter, a value, or {value, reason}"),
)

_BY_PATH = {k.path: k for k in KEYS}


def normalise(path: str) -> str:
    """``network.link[3]`` -> ``network.link[]``."""
    return re.sub(r"\[\d+\]", "[]", path)


def lookup(path: str) -> Key | None:
    """The key at ``path`` (indices allowed), or the ``*`` key of its table, or ``None``."""
    path = normalise(path)
    parent = path.rpartition(".")[0]
    return _BY_PATH.get(path) or _BY_PATH.get(f"{parent}.*" if parent else "*")


def is_table(path: str) -> bool:
    """``path`` is the top (``""``), a declared table, or one table of a declared array of tables."""
    path = normalise(path)
    if not path:
        return True
    if path.endswith("[]"):
        key = _BY_PATH.get(path[:-2])
        return key is not None and key.kind == "tables"
    key = _BY_PATH.get(path)
    return key is not None and key.kind == "table"


def children(table: str) -> Iterator[Key]:
    """The keys directly in ``table`` (``""``: the top level; ``network.link[]``: one override), in order."""
    table = normalise(table)
    return (k for k in KEYS if k.parent == table)
