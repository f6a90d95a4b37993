r"""The plug-in contract of a tracking algorithm: what it declares and the two pure functions it provides.

An algorithm sees, for follower ``i``:

- its own state ``s`` (plant ``x`` [, ``v``] and observer states), a mapping of arrays;
- the leader values it receives, ``leader`` (its :attr:`Algorithm.leader_fields`); ``b`` is its leader
  weight ``b_i`` (0 while it has no leader value);
- its **neighbour terms** ``nbr[q] = sum_j a_ij (q_i - q_j)`` for each exchanged quantity ``q``
  (:attr:`Algorithm.shared`);
- if it asks for it (:attr:`Algorithm.neighbour_view`), also ``view``: every sender's latest values with
  their stamps and ages (:class:`NeighbourEntry`), keyed by sender id, the leader under ``"leader"``.

Shapes are ``(dim,)`` with scalar ``b`` in an agent, or ``(N, dim)`` with ``b`` of shape ``(N, 1)`` in the
reference simulator, where ``nbr[q] = L @ Q``. Nothing here does I/O, reads a clock or draws randomness.

``observe(s, leader, b, p) -> obs``
    The estimates that are algebraic in the state (``u0_hat = z + b l x0`` …); the ones named in
    ``shared`` are what the follower publishes to its neighbours.
``rhs(s, obs, nbr, leader, b, p[, view=...]) -> (ds, u)``
    The time derivative of every state entry and the control ``u_i``: the equations as printed.

Three optional hooks (an algorithm without them still runs everywhere):

``discrete_step(s, obs, nbr, leader, b, p, step, ds) -> s_next``
    The state after one step of length ``step.h`` (:class:`~lftrack.agents.core.discrete.Step`) with the
    inputs held, for ``discretization = "implicit"``; ``ds`` is ``rhs``'s derivative at ``s`` (given, so it
    is not computed twice). The built-ins take their ``sgn`` terms implicitly
    (:mod:`lftrack.agents.core.discrete`). Without it every discretization is explicit Euler with ``rhs``.
``rebase(s, leader_old, b_old, leader_new, b_new, p) -> s``
    The state after the leader values in use change from ``(leader_old, b_old)`` to ``(leader_new,
    b_new)`` — the leader first heard, lost (``runtime.max_age``, a restart) or heard again; one of the two
    ``b`` is 0 — such that the observations (``observe``) do not jump. Without it they may.
``refresh(s, view, now, p) -> changes``
    A discrete update at every tick, before ``observe``, from the per-sender view (held values such as a
    relayed copy of the leader; ``now`` is the agent's clock). The reference simulator applies it at every
    step with the ideal view (every value fresh, information one hop per step).

Everything else — the wire fields, the telemetry and time-series names, the plotted panels and the
estimation errors in the metrics — is read from the declaration, so a new algorithm is one module.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from lftrack.agents.core.discrete import Step
from lftrack.agents.core.params import Params

__all__ = ["LEADER_SIGNALS", "Algorithm", "AlgorithmError", "Array", "NeighbourEntry", "State"]

Array = np.ndarray
State = dict[str, Array]
Leader = Mapping[str, Array]
Observe = Callable[[Mapping[str, Array], Leader, Any, Params], State]
Rhs = Callable[..., tuple[State, Array]]
Refresh = Callable[[Mapping[str, Array], Mapping[str, "NeighbourEntry"], float, Params], State]
DiscreteStep = Callable[[Mapping[str, Array], Mapping[str, Array], Mapping[str, Array], Leader, Any, Params, Step,
                         Mapping[str, Array]], State]
Rebase = Callable[[Mapping[str, Array], Leader, Any, Leader, Any, Params], State]

_PLANT = {1: ("x",), 2: ("x", "v")}
LEADER_SIGNALS = ("x0", "u0", "v0", "du0")  # du0 = du0/dt, for designs that extrapolate the leader


class AlgorithmError(ValueError):
    """An algorithm is unknown, cannot be imported, or declares something inconsistent."""


class NeighbourEntry(NamedTuple):
    """One sender's latest values as an algorithm with ``neighbour_view`` sees them."""

    values: Mapping[str, Array]  # the fields it sent
    stamp: float  # the sender's time stamp (the run's shared clock), s
    age: float  # receiver's time - stamp, s (0 on the ideal graph)
    weight: float  # a_ij for a neighbour, b_i for the leader


def _frozen(mapping: Mapping[str, Any] | None = None) -> dict[str, Any]:
    return dict(mapping or {})  # a copy: the declaration is not shared (a mappingproxy would not pickle)


@dataclass(frozen=True)
class Algorithm:
    """One tracking algorithm: its wiring facts and its two pure functions.

    ``estimates`` maps each estimate to the quantity it estimates (``{"x0_hat": "x0"}``; a follower's own
    signal such as ``"v"`` is allowed), in the order the panels are plotted. ``parameters`` are the
    algorithm's own gains beyond :class:`~lftrack.agents.core.params.Params`, with their defaults; a
    scenario's ``[params]`` may set them and ``p.extra[name]`` reads them. ``recorded`` lists the follower
    signals kept in telemetry and time series (default: plant, ``u``, observer states, shared fields and
    estimates).
    """

    name: str
    order: int  # 1: x' = u; 2: x' = v, v' = u
    leader_fields: tuple[str, ...]  # what the leader sends to followers with b_i > 0
    shared: tuple[str, ...]  # what a follower sends to its follower neighbours
    observer_states: tuple[str, ...]  # integrated observer states besides the plant
    observe: Observe
    rhs: Rhs
    summary: str = ""
    equations: tuple[str, ...] = ()  # the paper's equation labels
    estimates: Mapping[str, str] = field(default_factory=_frozen)
    parameters: Mapping[str, float] = field(default_factory=_frozen)
    recorded: tuple[str, ...] = ()
    neighbour_view: bool = False  # rhs also gets view= (per-sender values, stamps, ages)
    discrete_step: DiscreteStep | None = None  # the implicit step (see the module docstring)
    rebase: Rebase | None = None  # keeps the observations continuous when the leader values in use change
    refresh: Refresh | None = None  # discrete update at every tick from the view (see the module docstring)

    def __post_init__(self) -> None:
        if self.order not in _PLANT:
            raise AlgorithmError(f"algorithm {self.name!r}: order must be 1 or 2, got {self.order!r}")
        unknown = [q for q in self.leader_fields if q not in LEADER_SIGNALS]
        if unknown:
            raise AlgorithmError(f"algorithm {self.name!r}: leader_fields {unknown} are not leader signals "
                                 f"{list(LEADER_SIGNALS)}")
        if not self.shared and not self.leader_fields:
            raise AlgorithmError(f"algorithm {self.name!r} exchanges nothing (no shared or leader fields)")
        if self.neighbour_view and self.discrete_step is not None:
            raise AlgorithmError(f"algorithm {self.name!r}: discrete_step does not get the per-neighbour view; "
                                 "declare one of neighbour_view and discrete_step")
        clash = set(self.parameters) & set(Params.COMMON)
        if clash:
            raise AlgorithmError(f"algorithm {self.name!r}: parameters {sorted(clash)} clash with the common gains")
        object.__setattr__(self, "estimates", _frozen(self.estimates))
        object.__setattr__(self, "parameters", _frozen({k: float(v) for k, v in self.parameters.items()}))
        if not self.recorded:
            names = (*self.plant_states, "u", *self.observer_states, *self.shared, *self.estimates)
            object.__setattr__(self, "recorded", tuple(dict.fromkeys(names)))

    @property
    def plant_states(self) -> tuple[str, ...]:
        return _PLANT[self.order]

    @property
    def states(self) -> tuple[str, ...]:
        return self.plant_states + self.observer_states

    def describe(self) -> dict[str, Any]:
        """The declaration as plain data (run records, ``metrics.json``, the analysis of a saved run)."""
        return {"name": self.name, "order": self.order, "leader_fields": list(self.leader_fields),
                "shared": list(self.shared), "states": list(self.states), "recorded": list(self.recorded),
                "estimates": dict(self.estimates), "parameters": dict(self.parameters),
                "neighbour_view": self.neighbour_view, "implicit_step": self.discrete_step is not None,
                "refresh": self.refresh is not None,
                "summary": self.summary, "equations": list(self.equations)}

    def advance(self, s: Mapping[str, Array], obs: Mapping[str, Array], nbr: Mapping[str, Array], leader: Leader,
                b: Any, p: Params, step: Step, *, ds: Mapping[str, Array], implicit: bool) -> State:
        """The state after ``step.h`` with the inputs held: ``discrete_step`` when ``implicit`` and declared,
        else explicit Euler with ``ds`` (``rhs`` at ``s``). The one place both the agents and the reference
        simulator take a step."""
        if implicit and self.discrete_step is not None:
            return self.discrete_step(s, obs, nbr, leader, b, p, step, ds)
        return {k: v + step.h * ds[k] for k, v in s.items()}

    def initial_state(self, x: Array, v: Array | None, p: Params) -> State:
        """Plant at ``x`` (``v``), every observer state zero except ``d = d0`` (the scenario's choice)."""
        s: State = {"x": np.array(x, dtype=float)}
        if self.order == 2:
            if v is None:
                raise AlgorithmError(f"{self.name} is second order: initial velocities are required")
            s["v"] = np.array(v, dtype=float)
        for name in self.observer_states:
            s[name] = np.full_like(s["x"], p.d0 if name == "d" else 0.0)
        return s
