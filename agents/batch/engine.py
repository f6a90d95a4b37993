"""The batched engine: many virtual runs of one scenario at once, the agents' algebra on ``(B, N, dim)`` arrays.

Every follower of every run ticks on the shared grid ``t_k = k / rate`` and does what
:meth:`~lftrack.agents.runtime.agent.FollowerCore.tick` does, in the same order and with the same arithmetic:

1. steps over ``t_k - t_{k-1}`` with the previous tick's inputs held (:meth:`Algorithm.advance`: explicit Euler or
   the algorithm's implicit ``discrete_step``);
2. takes the copies that arrived (:class:`~lftrack.agents.batch._links.Mailbox`, its loops over links compiled
   in :mod:`~lftrack.agents.batch._kernels`), drops values older than ``runtime.max_age``;
3. evaluates the leader values in use (``b`` = 0 until the leader is heard; ``rebase`` when ``b`` switches), the
   neighbour terms ``sum_j a_ij (q_i - q_j)`` over the neighbours heard (summed in the agent's neighbour order),
   ``observe`` and ``rhs`` of the plug-in, called once on arrays with a leading batch axis;
4. stops an agent whose ``u`` is not finite (it sends nothing more, its records end), and sends the shared fields
   to every neighbour through the link faults.

The leader is :class:`~lftrack.agents.runtime.agent.LeaderCore`'s Euler recursion on all ticks at once (one for
the batch: it hears nobody, so faults cannot change it). A message costs one tick at least (the one-tick
staleness of real agents).

The tick has two forms with the same results: compiled (:mod:`._compiled`: the plug-in's functions traced once
into scalar code, the whole tick one numba function; the default) and numpy (the plug-in's functions called on
the arrays, as above; for plug-ins the tracer cannot follow, and where numba is missing: :func:`why_not_compiled`).

What cannot be batched (:func:`unbatchable`): tick jitter, clock offsets, crashes, different tick rates, and
algorithms with ``refresh`` or ``neighbour_view`` (per-sender views): those run on the agent runner.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lftrack.agents.batch import _compiled, _kernels
from lftrack.agents.batch._links import LinkDraws, LinkSet, Mailbox, plan_arrays
from lftrack.agents.core.algorithm import LEADER_SIGNALS
from lftrack.agents.core.discrete import Step
from lftrack.agents.core.params import Params
from lftrack.agents.runtime.agent import DivergedError
from lftrack.scenarios import Scenario
from lftrack.transport.faults import FaultModel

__all__ = ["BatchRuns", "leader_track", "simulate_batch", "ticks_of", "to_compile", "unbatchable", "warm_up",
           "why_not_compiled"]


def unbatchable(scenario: Scenario, models: list[FaultModel] | None = None) -> list[str]:
    """Why ``scenario`` (with ``models``) cannot run on the batched engine; empty when it can."""
    why, rt, alg = [], scenario.runtime, scenario.algorithm
    if len({rt.rate_of(a) for a in scenario.agent_ids}) > 1:
        why.append("agents tick at different rates")
    if rt.jitter:
        why.append("tick jitter")
    if alg.refresh is not None or alg.neighbour_view:
        why.append(f"algorithm {alg.name} uses per-sender views (refresh / neighbour_view)")
    for model in models or [scenario.faults]:
        if model.crashes:
            why.append("crashes (and restarts)")
        if any(model.clock_offsets.values()):
            why.append("clock offsets")
    return sorted(set(why))


def ticks_of(scenario: Scenario, duration: float) -> np.ndarray:
    """The tick times ``k / rate`` an agent of the virtual runner ticks at, up to ``duration + half a period``."""
    rate = scenario.runtime.rate_hz if not scenario.runtime.rates else scenario.runtime.rate_of("leader")
    k = np.arange(math.floor((duration + 0.5 / rate) * rate) + 2)
    t = (k + 0.0) / rate
    return t[t <= duration + 0.5 / rate]


def record_ticks(t: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """The ticks the merge onto ``grid`` reads: the tick at a grid point, else the two around it."""
    idx = np.clip(np.searchsorted(t, grid), 0, t.size - 1)
    exact = t[idx] == grid
    need = np.concatenate([idx, np.maximum(idx[~exact] - 1, 0), [0, t.size - 1]])
    return np.unique(need)


@dataclass
class BatchRuns:
    """What a batch produced: the recorded signals at the ticks the merge needs, and the network's counts."""

    t: np.ndarray  # (K,) tick times
    duration: float  # simulated s
    rec: np.ndarray  # (S,) tick indices recorded
    leader: dict[str, np.ndarray]  # x0, v0, u0: (S, dim)
    followers: dict[str, np.ndarray]  # recorded signal -> (S, B, N, dim)
    died: np.ndarray  # (B, N) tick of divergence (K: never)
    sent: np.ndarray  # (B, N, S_f) messages published per follower link (the leader publishes at every tick)
    boxes: dict[str, Mailbox]  # "followers", "leader"
    links: dict[str, LinkSet]
    ages: dict[str, np.ndarray]  # per mailbox: (K, B, N, S) sender tick held at each tick (-1 none)
    faults: dict[str, np.ndarray]  # per run (B,): offered, lost, partitioned, duplicated, closed
    compiled: bool = False  # the tick ran compiled (else in numpy: engine.why_not_compiled says why)
    # network_of's tick-period statistics by (ticks, speed): the same for every run that ticked as long
    periods: dict[tuple[int, float], tuple[float | None, float | None]] = field(default_factory=dict, repr=False)


def follower_links(scenario: Scenario) -> LinkSet:
    g = scenario.graph
    ids = g.ids
    nbrs = [list(g.neighbours(i).items()) for i in range(g.n)]
    width = max(1, max(len(n) for n in nbrs))
    valid = np.zeros((g.n, width), dtype=bool)
    src = np.zeros((g.n, width), dtype=np.int64)
    weight = np.zeros((g.n, width))
    names = []
    for i, row in enumerate(nbrs):
        names.append(tuple((ids[j], ids[i]) for j, _ in row) + (("", ""),) * (width - len(row)))
        for s, (j, w) in enumerate(row):
            valid[i, s], src[i, s], weight[i, s] = True, j, w
    return LinkSet(tuple(names), valid, src, weight)


def leader_links(scenario: Scenario) -> LinkSet:
    g = scenario.graph
    valid = (g.b > 0).reshape(-1, 1)
    names = tuple(((("leader", f),) if valid[i, 0] else (("", ""),)) for i, f in enumerate(g.ids))
    return LinkSet(names, valid, np.zeros_like(valid, dtype=np.int64), g.b.reshape(-1, 1).astype(float))


def leader_track(scenario: Scenario, t: np.ndarray) -> dict[str, np.ndarray]:
    """What the leader sends and records at every tick ``t``: ``{field: (K, dim)}``, as :class:`LeaderCore`
    (one Euler step per tick: :meth:`~lftrack.agents.core.leader.LeaderModel.euler_track`).

    The same for every run of a scenario (the leader hears nobody); compute it once per sweep."""
    alg = scenario.algorithm
    track = scenario.leader.euler_track(t, with_du0="du0" in alg.leader_fields)
    bad = ~np.isfinite(sum(v.sum(axis=1) for v in track.values()))
    if bad.any():
        raise DivergedError(f"leader: non-finite state at t = {t[np.argmax(bad)]:g}")
    return track


def _batched_params(p: Params) -> Params:
    tau = np.asarray(p.tau, dtype=float)
    return p if tau.ndim == 0 else Params(**{**p.__dict__, "tau": tau.reshape(-1, 1)})


def simulate_batch(scenario: Scenario, models: list[FaultModel], seeds: list[int], *,
                   duration: float, grid: np.ndarray, leader: dict[str, np.ndarray] | None = None,
                   compiled: bool | None = None) -> BatchRuns:
    """Run ``scenario`` once per ``(models[b], seeds[b])``; records the ticks that the merge onto ``grid`` needs.

    Run ``b`` draws its link faults from ``SeedSequence([seeds[b], 12, kind])``: runs with the same seed share their
    random numbers (common random numbers across the cells of a sweep), whatever else is in the batch."""
    why = unbatchable(scenario, models)
    if why:
        raise ValueError(f"{scenario.name} cannot run on the batched engine ({', '.join(why)}); use the agent runner")
    with np.errstate(all="ignore"):  # a diverging run overflows: its agents stop, as in the agent runner
        return _simulate(scenario, models, seeds, duration, grid, leader, compiled)


def warm_up(scenario: Scenario) -> None:
    """Compile (or load from the disk cache) the loops a batch of ``scenario`` runs: a few ticks of one run.
    Before starting worker processes, so that they load the loops instead of each compiling them."""
    t = ticks_of(scenario, 0.0)
    simulate_batch(scenario, [FaultModel()], [0], duration=3 / scenario.runtime.rate_of("leader"), grid=t[:1])


@dataclass
class _Tick:
    """What both forms of the tick loop (:func:`_numpy_ticks`, :func:`_compiled_ticks`) work on."""

    scenario: Scenario
    p: Params
    implicit: bool
    t: np.ndarray
    slot_of: np.ndarray  # (K,) row of the record written at each tick, -1 none
    max_age: float
    faults: dict[str, LinkDraws]
    links: dict[str, LinkSet]
    boxes: dict[str, Mailbox]
    alive: np.ndarray  # (B, N), cleared in place where a follower diverges
    died: np.ndarray  # (B, N)
    state: dict[str, np.ndarray]
    record: np.ndarray  # (signals, rows, B, N, dim)
    ages: dict[str, np.ndarray]
    signal_field: np.ndarray


def _simulate(scenario: Scenario, models: list[FaultModel], seeds: list[int], duration: float, grid: np.ndarray,
              leader: dict[str, np.ndarray] | None, compiled: bool | None) -> BatchRuns:
    alg, g, rt = scenario.algorithm, scenario.graph, scenario.runtime
    B, N, dim = len(models), g.n, scenario.dim
    rate = rt.rate_of("leader")
    t = ticks_of(scenario, duration)
    K = t.size
    rec = record_ticks(t, grid)
    slot_of = np.full(K, -1)
    slot_of[rec] = np.arange(rec.size)
    links = {"followers": follower_links(scenario), "leader": leader_links(scenario)}
    faults = {k: LinkDraws(ls, models, [np.random.SeedSequence([seed, 12, j]) for seed in seeds], rate)
              for j, (k, ls) in enumerate(links.items())}
    fl, ll = links["followers"], links["leader"]
    track = leader_track(scenario, t) if leader is None else leader
    ring = faults["followers"].max_after + 2
    lead_history = np.stack([track[q] for q in alg.leader_fields], axis=1)[:, None, None]  # (K, 1, 1, F, dim)
    alive = np.ones((B, N), dtype=bool)
    boxes = {"followers": Mailbox(alg.shared, (B, *fl.valid.shape), ring, np.zeros((ring, B, N, len(alg.shared), dim)),
                                  fl.src, alive),
             "leader": Mailbox(alg.leader_fields, (B, N, 1), faults["leader"].max_after + 2,
                               np.ascontiguousarray(lead_history), ll.src, np.ones((B, 1), dtype=bool))}
    tick = _Tick(
        scenario, _batched_params(scenario.params), rt.discretization == "implicit", t, slot_of,
        -1.0 if rt.max_age is None else rt.max_age, faults, links, boxes, alive, np.full((B, N), K),
        {k: np.broadcast_to(v, (B, N, dim)).copy()
         for k, v in alg.initial_state(scenario.x_init, scenario.v_init, scenario.params).items()},
        np.empty((len(alg.recorded), rec.size, B, N, dim)),  # every row is written
        {k: np.empty((K, *box.held.shape), dtype=np.int32) for k, box in boxes.items()},  # written every tick
        np.array([alg.leader_fields.index(q) if q in alg.leader_fields else -1 for q in LEADER_SIGNALS]))
    run = _compiled_tick(scenario, tick.p, tick.implicit) if compiled is not False else None
    if compiled and run is None:
        raise ValueError(f"{scenario.name}: the tick cannot be compiled ({why_not_compiled(scenario)})")
    if run is None:
        _numpy_ticks(tick)
    else:
        _compiled_ticks(tick, *run)
    for box in boxes.values():
        box.drain(K, alive)
    counts = {name: sum(lf.counts[name].sum(axis=(1, 2)) for lf in faults.values())
              for name in ("offered", "lost", "partitioned", "duplicated")}
    counts["closed"] = boxes["followers"].closed.sum(axis=(1, 2))  # in flight when their sender diverged
    sent = faults["followers"].counts["offered"]  # every message a live follower published, per link
    lead_rec = {name: track[name][rec] for name in ("x0", "v0", "u0")}
    recorded = dict(zip(alg.recorded, tick.record, strict=True))
    return BatchRuns(t, float(duration), rec, lead_rec, recorded, tick.died, sent, boxes, links, tick.ages, counts,
                     compiled=run is not None)


def why_not_compiled(scenario: Scenario) -> str:
    """Why the batched engine runs ``scenario``'s tick in numpy rather than compiled; empty when it compiles it."""
    if _kernels.UNCOMPILED:
        return _kernels.UNCOMPILED
    try:
        _tick_program(scenario, _batched_params(scenario.params), scenario.runtime.discretization == "implicit")
    except Exception as exc:  # whatever stops the tracer or the loader: the numpy tick runs (and raises it)
        return f"algorithm {scenario.algorithm.name}: {exc}"
    return ""


def to_compile(scenarios: Iterable[Scenario]) -> list[str]:
    """The algorithms of ``scenarios`` whose compiled tick the first batched run here will compile (it is not in
    numba's disk cache yet; best effort, as :func:`._kernels.cached`)."""
    if _kernels.UNCOMPILED:
        return []
    names, numpy_tick = [], False
    for sc in scenarios:
        run = _compiled_tick(sc, _batched_params(sc.params), sc.runtime.discretization == "implicit")
        numpy_tick |= run is None
        if run is not None and not _compiled.cached(run[1]) and sc.algorithm.name not in names:
            names.append(sc.algorithm.name)
    if not _kernels.cached(numpy_tick):
        names.append("the loops over links")
    return names


def _tick_program(scenario: Scenario, p: Params, implicit: bool) -> tuple[Any, _compiled.TickProgram]:
    program = _compiled.trace_tick(scenario.algorithm, p, implicit=implicit, n=scenario.graph.n)
    return _compiled.load(program), program


def _compiled_tick(scenario: Scenario, p: Params, implicit: bool) -> tuple[Any, _compiled.TickProgram] | None:
    if _kernels.UNCOMPILED:
        return None
    try:
        return _tick_program(scenario, p, implicit)
    except Exception:  # see why_not_compiled
        return None


def _compiled_ticks(c: _Tick, run: Any, program: _compiled.TickProgram) -> None:
    """The ticks in the compiled form: ``run`` goes on until a follower diverges or the faults need their next
    block of draws, and is resumed where it stopped."""
    alg, (B, N), dim = c.scenario.algorithm, c.alive.shape, c.scenario.dim
    fl, fbox, lbox = c.links["followers"], c.boxes["followers"], c.boxes["leader"]
    buffer = lambda: np.zeros((B, N, dim))  # noqa: E731
    states = tuple(np.ascontiguousarray(c.state[q]) for q in alg.states)
    observed = tuple(buffer() for _ in program.observed)
    derivatives = tuple(buffer() for _ in alg.states)
    held = (buffer(), np.zeros((len(alg.shared), B, N, dim)), np.zeros((len(LEADER_SIGNALS), B, N, dim)),
            np.zeros(B * N * dim), np.zeros(B * N * dim))  # u, nbr, leader values, b and degree per element
    pf = program.per_follower  # (n, N) -> per element of the flat (B, N, dim) views
    per_follower = np.ascontiguousarray(np.broadcast_to(pf[:, None, :, None], (pf.shape[0], B, N, dim)).reshape(
        pf.shape[0], B * N * dim))
    f_plan = l_plan = None
    k, resume, f_valid = 0, False, np.ascontiguousarray(fl.valid)
    while True:
        f_arrays = plan_arrays(f_plan, fbox.held.shape)
        l_arrays = plan_arrays(l_plan, lbox.held.shape)
        k, why = run(k, c.t.size, resume, c.t, c.slot_of, c.max_age, c.alive, c.died, fbox.arrays,
                     c.ages["followers"], f_valid, np.ascontiguousarray(fl.weight), lbox.arrays, c.ages["leader"],
                     np.ascontiguousarray(c.links["leader"].valid), np.ascontiguousarray(c.links["leader"].weight),
                     c.signal_field, fbox.in_flight, lbox.in_flight, *f_arrays, *l_arrays,
                     0 if f_plan is None else f_plan.start, 0 if f_plan is None else f_plan.end, c.record,
                     program.scalars, per_follower, *states, *observed, *derivatives, *held)
        if why == _compiled.DONE:
            return
        if why == _compiled.DIED:
            c.faults["followers"].stop(k, (c.died == k)[:, fl.src] & f_valid[None])
        if f_plan is None or k >= f_plan.end:
            f_plan = c.faults["followers"].block(k, c.t, None if c.alive.all() else c.alive[:, fl.src])
            l_plan = c.faults["leader"].block(k, c.t, None)
        resume = True


def _numpy_ticks(c: _Tick) -> None:
    """The ticks in numpy, the plug-in's functions called on ``(B, N, dim)`` arrays."""
    alg, t, p, state, alive, died, faults = c.scenario.algorithm, c.t, c.p, c.state, c.alive, c.died, c.faults
    fl, ll = c.links["followers"], c.links["leader"]
    fbox, lbox = c.boxes["followers"], c.boxes["leader"]
    f_arrays, l_arrays = fbox.arrays, lbox.arrays
    f_flight, l_flight = fbox.in_flight, lbox.in_flight
    f_valid, l_valid = np.ascontiguousarray(fl.valid), np.ascontiguousarray(ll.valid)
    f_weight, l_weight = np.ascontiguousarray(fl.weight), np.ascontiguousarray(ll.weight)
    everybody_alive = True
    shape = (*alive.shape, c.scenario.dim)
    held = None  # (leader, b, nbr, degree, obs, rate) of the previous tick
    for k in range(t.size):
        now = t[k]
        if held is not None:
            lead, b_in, nbr, degree, obs, ds = held
            state = alg.advance(state, obs, nbr, lead, b_in, p, Step(now - t[k - 1], degree), ds=ds,
                                implicit=c.implicit)
        heard_f, degree, lead, b_new = _kernels.receive(k, t, c.max_age, alive, f_arrays, c.ages["followers"][k],
                                                        f_valid, f_weight, l_arrays, c.ages["leader"][k], l_valid,
                                                        l_weight, c.signal_field)
        lead_new = dict(zip(LEADER_SIGNALS, lead, strict=True))
        if held is not None and alg.rebase is not None:
            changed = held[1] != b_new
            if changed.any():
                moved = alg.rebase(state, held[0], held[1], lead_new, b_new, p)
                state = {q: np.where(changed, moved[q], v) for q, v in state.items()}
        obs = alg.observe(state, lead_new, b_new, p)
        shared = _c_arrays((obs[q] for q in alg.shared), shape)
        nbr = dict(zip(alg.shared, _kernels.neighbour_sums(shared, fbox.values, heard_f, f_weight), strict=True))
        ds, u = alg.rhs(state, obs, nbr, lead_new, b_new, p)
        bad = alive & ~np.isfinite(u.sum(axis=-1))  # per follower, as an agent checks its own u
        if bad.any():
            died[bad] = k
            alive &= ~bad
            everybody_alive = False
            faults["followers"].stop(k, bad[:, fl.src] & f_valid[None])
        held = (lead_new, b_new, nbr, degree, obs, ds)
        if c.slot_of[k] >= 0:
            last = {**state, **obs, "u": u}
            _kernels.record(c.slot_of[k], _c_arrays((last[name] for name in alg.recorded), shape), c.record, alive)
        # the messages of this tick: the followers' values go into the ring their copies are read from
        f_sent, f_after, f_delay, f_dup, f_delay2 = faults["followers"].plan(
            k, t, None if everybody_alive else alive[:, fl.src])
        l_sent, l_after, l_delay, l_dup, l_delay2 = faults["leader"].plan(k, t, None)
        _kernels.send(k, now, shared, fbox.history, f_sent, f_after, f_delay, f_flight, l_sent, l_after, l_delay,
                      l_flight)
        for flight, dup, delay2 in ((f_flight, f_dup, f_delay2), (l_flight, l_dup, l_delay2)):
            if dup is not None:  # the second copies, with their own delays
                _kernels.post(k, now, dup > 0, dup, delay2, flight, 1)


def _c_arrays(arrays: Iterable[np.ndarray], shape: tuple[int, ...]) -> tuple[np.ndarray, ...]:
    """C-contiguous float arrays of ``shape`` (an observation of shape ``(B, N, 1)`` broadcast), as the compiled
    loops take them (a no-op for what numpy's arithmetic returns)."""
    return tuple(np.ascontiguousarray(a if np.shape(a) == shape else np.broadcast_to(a, shape), dtype=float)
                 for a in arrays)
