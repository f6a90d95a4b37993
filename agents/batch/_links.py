"""Per-link mailboxes and fault draws as arrays: the batched form of :mod:`lftrack.transport.faults`.

Links of one kind (follower → follower, or leader → follower) are laid out as ``(B, N, S)``: run ``b``,
receiver ``i``, slot ``s`` (the ``s``-th sender of ``i``). A :class:`Mailbox` holds the latest value per link
(``held`` = the sender's tick index, ``-1`` not heard) and a ring of pending deliveries, one entry per
``(use tick, link)`` (copies of one link used at the same tick: the newest is kept, and the copies are counted
in their order of arrival as :meth:`FollowerCore.on_message` counts them), walked by the compiled loops of
:mod:`._kernels`; :class:`LinkDraws` decides, a block of ticks at a time (the faults do not depend on the
agents' values), which links send and after how many ticks the copy is used, with the semantics of
:class:`~lftrack.transport.faults.FaultInjector`:

- delay law plus uniform jitter, clipped at 0, then the delivery rule of
  :data:`~lftrack.transport.faults.DELIVERY_LEAD`: a copy sent at tick ``k`` with delay ``D`` is used at tick
  ``k + max(1, ceil((D - lead) rate))`` (a delay of exactly ``m`` ticks costs ``m`` ticks, 0 costs one);
- Bernoulli loss, or a Gilbert–Elliott chain stepped once per message; duplication (a second copy with its own
  delay); partitions by send time. The mailbox keeps a copy only if it is newer than the one held (stale
  copies and duplicates are dropped), as :meth:`FollowerCore.on_message` does.

Random numbers: each run has its own generator (``SeedSequence([seed, 12, kind])``), drawn in blocks of ticks, so
a run's draws do not depend on the other runs of its batch. They are not the agent runner's streams: a batched
run with random faults equals the agent runner in distribution over seeds, not draw for draw. Delays of the
unbounded laws (normal, lognormal) are capped at :data:`MAX_DELAY_S`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lftrack.agents.batch import _kernels
from lftrack.transport.faults import (
    DELIVERY_LEAD,
    Constant,
    FaultModel,
    GilbertElliott,
    LinkFaults,
    LogNormal,
    Normal,
    Uniform,
)

__all__ = ["MAX_DELAY_S", "LinkDraws", "LinkSet", "Mailbox", "plan_arrays", "use_after"]

MAX_DELAY_S = 60.0  # cap of the unbounded delay laws (normal, lognormal), simulated s
_BLOCK = 256  # ticks of random numbers drawn per run at once
_U = ("delay", "jitter", "loss", "chain", "dup", "delay2", "jitter2")


def use_after(delay: np.ndarray, rate: float) -> np.ndarray:
    """Ticks after its send tick at which a copy with ``delay`` (s) is used (the DELIVERY_LEAD rule)."""
    wait = (delay - DELIVERY_LEAD) * rate
    return np.maximum(np.ceil(wait - 1e-9), 1).astype(np.int64)


def _bound(law: object) -> float:
    if isinstance(law, Constant):
        return law.value
    if isinstance(law, Uniform):
        return law.high
    return MAX_DELAY_S


@dataclass(frozen=True)
class LinkSet:
    """The links of one kind: ``src[i, s]`` (a follower index, or -1 for the leader) → receiver ``i``."""

    names: tuple[tuple[tuple[str, str], ...], ...]  # per receiver, its (src, dst) per slot ("" when padding)
    valid: np.ndarray  # (N, S) bool: the slot is a link
    src: np.ndarray  # (N, S) int: sender follower index (0 for padding and for the leader)
    weight: np.ndarray  # (N, S) float: a_ij (b_i for the leader)


class LinkDraws:
    """The fault parameters of ``links`` for each run's model, and the per-tick draws."""

    def __init__(self, links: LinkSet, models: list[FaultModel], seeds: list[np.random.SeedSequence],
                 rate: float) -> None:
        self.rate, B = rate, len(models)
        N, S = links.valid.shape
        shape = (B, N, S)
        self.p_loss, self.p_dup, self.jitter = np.zeros(shape), np.zeros(shape), np.zeros(shape)
        self.const = np.zeros(shape)
        self.family = np.zeros(shape, dtype=np.int8)  # 0 constant, 1 uniform, 2 normal, 3 lognormal
        self.a, self.b = np.zeros(shape), np.zeros(shape)  # (low, high), (mean, std), (median, sigma)
        self.ge = np.zeros(shape, dtype=bool)
        self.ge_p = np.zeros((4, *shape))  # p_gb, p_bg, loss_good, loss_bad
        self.windows: list[tuple[float, float, np.ndarray]] = []
        bound = 0.0
        for b, model in enumerate(models):
            for i, row in enumerate(links.names):
                for s, (src, dst) in enumerate(row):
                    if not src:
                        continue
                    f: LinkFaults = model.link(src, dst)
                    bound = max(bound, _bound(f.delay) + f.jitter)
                    self._set(b, i, s, f)
                    for start, end in model.windows(src, dst):
                        cut = np.zeros(shape, dtype=bool)
                        cut[b, i, s] = True
                        self.windows.append((start, end, cut))
        self.valid = np.broadcast_to(links.valid, shape)
        self.random_delay = bool((self.family > 0).any() or (self.jitter > 0).any())
        self.lossy = bool((self.p_loss > 0).any() or self.ge.any())
        self.dups = bool((self.p_dup > 0).any())
        self.bursts = bool(self.ge.any())
        self.uniform = bool((self.family == 1).any())
        self.normal = bool((self.family >= 2).any())
        self.max_after = int(use_after(np.array([min(bound, MAX_DELAY_S)]), rate)[0])
        fixed = use_after(np.where(self.valid, self.const, self.const.max(initial=0.0)), rate)
        self.fixed_after = np.array(np.broadcast_to(fixed, shape), dtype=np.int64)  # writable: one compiled form
        self.fixed_delay = np.array(np.minimum(self.const, MAX_DELAY_S), dtype=float)
        self.bad = np.zeros(shape, dtype=bool)
        self._rngs = [np.random.default_rng(s) for s in seeds]
        self.counts = {k: np.zeros(shape, dtype=np.int64) for k in ("offered", "lost", "partitioned", "duplicated")}
        self._plan: _Plan | None = None

    def _set(self, b: int, i: int, s: int, f: LinkFaults) -> None:
        law, at = f.delay, (b, i, s)
        if isinstance(law, Constant):
            self.const[at] = law.value
        elif isinstance(law, Uniform):
            self.family[at], self.a[at], self.b[at] = 1, law.low, law.high
        elif isinstance(law, Normal):
            self.family[at], self.a[at], self.b[at] = 2, law.mean, law.std
        elif isinstance(law, LogNormal):
            self.family[at], self.a[at], self.b[at] = 3, np.log(law.median), law.sigma
        self.jitter[at], self.p_dup[at] = f.jitter, f.duplicate
        if isinstance(f.loss, GilbertElliott):
            self.ge[at] = True
            self.ge_p[:, b, i, s] = (f.loss.p_gb, f.loss.p_bg, f.loss.loss_good, f.loss.loss_bad)
        else:
            self.p_loss[at] = f.loss.p

    def _needed(self) -> tuple[str, ...]:
        names = []
        if self.random_delay:
            names += ["delay", "jitter"]
        if self.lossy:
            names += ["loss"] + (["chain"] if self.bursts else [])
        if self.dups:
            names += ["dup", "delay2", "jitter2"]
        return tuple(names)

    def _draws(self, size: int) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        """The next block's uniforms ``(size, B, N, S)`` per purpose (and normals ``(size, 2, B, N, S)``): each run
        draws :data:`_BLOCK` ticks from its own stream, the last block's tail unused."""
        shape = self.const.shape[1:]
        names = self._needed()
        stacked = np.empty((_BLOCK, len(names), len(self._rngs), *shape))
        for b, rng in enumerate(self._rngs):  # each run its own stream: independent of the batch's make-up
            stacked[:, :, b] = rng.random((_BLOCK, len(names), *shape))
        normal = None
        if self.normal:
            normal = np.stack([rng.standard_normal((_BLOCK, 2, *shape)) for rng in self._rngs], axis=2)[:size]
        return {name: stacked[:size, j] for j, name in enumerate(names)}, normal

    def _delay(self, u: np.ndarray, jit: np.ndarray, z: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """``(after, delay)``: the ticks after which copies are used, and their delays (s)."""
        d = self.const
        if self.uniform:
            d = np.where(self.family == 1, self.a + (self.b - self.a) * u, d)
        if z is not None:
            d = np.where(self.family == 2, self.a + self.b * z, d)
            d = np.where(self.family == 3, np.exp(self.a + self.b * z), d)
        d = np.maximum(d + self.jitter * (2.0 * jit - 1.0), 0.0)
        d = np.minimum(d, MAX_DELAY_S)
        return use_after(d, self.rate), d

    def plan(self, k: int, t: np.ndarray, alive: np.ndarray | None) -> tuple[np.ndarray, ...]:
        """Which links deliver the copy sent at tick ``k``, after how many ticks and which delay (s), and which send a
        second copy.

        Returns ``(delivered, after, delay, after2 or None, delay2 or None)``, each ``(B, N, S)``; ``after2 > 0``
        where a duplicate leaves.
        The links' fates are drawn a block of :data:`_BLOCK` ticks at a time (``alive``: ``(B, N, S)``, whether
        each link's sender is alive at the block's first tick, None when all are) and counted then in
        :attr:`counts`; :meth:`stop` takes back what a sender that stops later in the block would have sent."""
        plan = self.block(k, t, alive)
        i = k - plan.start
        after, delay = (plan.after, plan.delay) if plan.after.ndim == 3 else (plan.after[i], plan.delay[i])
        if plan.duplicated is not None and plan.duplicated[i].any():
            return plan.delivered[i], after, delay, plan.after2[i], plan.delay2[i]
        return plan.delivered[i], after, delay, None, None

    def block(self, k: int, t: np.ndarray, alive: np.ndarray | None) -> _Plan:
        """The block of draws tick ``k`` is in, drawn now if ``k`` is past the last one (see :meth:`plan`)."""
        if self._plan is None or k >= self._plan.end:
            self._plan = self._plan_block(k, t, alive)
        return self._plan

    def stop(self, k: int, links: np.ndarray) -> None:
        """The senders of ``links`` ``(B, N, S)`` send nothing from tick ``k`` on: uncount the rest of the block."""
        plan = self._plan
        if plan is None or k >= plan.end:
            return
        rest = slice(k - plan.start, None)
        for name, mask in (("offered", plan.sending), ("lost", plan.lost), ("partitioned", plan.cut),
                           ("duplicated", plan.duplicated)):
            if mask is not None:
                self.counts[name] -= (mask[rest] & links).sum(axis=0)
        keep = np.ones(plan.delivered.shape, dtype=bool)
        keep[rest] = ~links
        plan.delivered = plan.delivered & keep
        if plan.duplicated is not None:
            plan.duplicated = plan.duplicated & keep
            plan.after2 = np.where(keep, plan.after2, 0)

    def _plan_block(self, k0: int, t: np.ndarray, alive: np.ndarray | None) -> _Plan:
        size = min(_BLOCK, t.size - k0)
        shape = (size, *self.valid.shape)
        sending = np.broadcast_to(self.valid if alive is None else self.valid & alive, shape)
        self.counts["offered"] += size * sending[0]
        plan = _Plan(k0, k0 + size, sending, sending, self.fixed_after, self.fixed_delay)
        if not (self.random_delay or self.lossy or self.dups or self.windows):
            plan.delivered = np.ascontiguousarray(sending)  # the compiled loops take C arrays
            return plan
        u, z = self._draws(size)
        if self.random_delay:
            plan.after, plan.delay = self._delay(u["delay"], u["jitter"], None if z is None else z[:, 0])
        delivered = sending
        sent_at = t[k0:k0 + size, None, None, None]
        for start, end, links in self.windows:
            inside = (start <= sent_at) & (sent_at < end)
            if inside.any():
                plan.cut = (inside & links) if plan.cut is None else plan.cut | (inside & links)
        if plan.cut is not None:
            plan.cut &= sending
            self.counts["partitioned"] += plan.cut.sum(axis=0)
            delivered = delivered & ~plan.cut
        if self.lossy:
            p = self.p_loss
            if self.bursts:  # the chain steps once per message sent, in order
                p_gb, p_bg, good, bad_loss = self.ge_p
                p = np.empty(shape)
                for i in range(size):
                    p[i] = np.where(self.ge, np.where(self.bad, bad_loss, good), self.p_loss)
                    step = np.where(self.bad, u["chain"][i] >= p_bg, u["chain"][i] < p_gb)
                    self.bad = np.where(self.ge & sending[i], step, self.bad)
            plan.lost = (u["loss"] < p) & delivered
            self.counts["lost"] += plan.lost.sum(axis=0)
            delivered = delivered & ~plan.lost
        if self.dups:
            plan.duplicated = delivered & (u["dup"] < self.p_dup)
            self.counts["duplicated"] += plan.duplicated.sum(axis=0)
            after2, plan.delay2 = self._delay(u["delay2"], u["jitter2"], None if z is None else z[:, 1])
            plan.after2 = np.where(plan.duplicated, after2, 0)
        plan.delivered = np.ascontiguousarray(delivered)
        return plan


def plan_arrays(plan: _Plan | None, shape: tuple[int, int, int]) -> tuple:
    """``(delivered, after, delay, after2, delay2, duplicates)`` of ``plan`` as the compiled tick takes them: each
    ``(ticks or 1, B, N, S)`` C arrays (one row where the same at every tick, zeros where no duplicates), and
    whether any copy is duplicated. No plan: one tick that delivers nothing."""
    one = (1, *shape)
    if plan is None:
        return (np.zeros(one, dtype=bool), np.ones(one, dtype=np.int64), np.zeros(one), np.zeros(one, dtype=np.int64),
                np.zeros(one), False)
    after, delay = (plan.after[None], plan.delay[None]) if plan.after.ndim == 3 else (plan.after, plan.delay)
    dup = plan.duplicated is not None
    after2 = plan.after2 if dup else np.zeros(one, dtype=np.int64)
    delay2 = plan.delay2 if dup else np.zeros(one)
    c = np.ascontiguousarray
    return (c(plan.delivered), c(after, dtype=np.int64), c(delay, dtype=float), c(after2, dtype=np.int64),
            c(delay2, dtype=float), dup)


@dataclass
class _Plan:
    """One block of ticks ``[start, end)`` of a link kind: ``(ticks, B, N, S)`` arrays."""

    start: int
    end: int
    sending: np.ndarray
    delivered: np.ndarray
    after: np.ndarray  # (B, N, S) the same at every tick, or (ticks, B, N, S)
    delay: np.ndarray  # s, shaped as after
    after2: np.ndarray | None = None
    delay2: np.ndarray | None = None
    lost: np.ndarray | None = None
    cut: np.ndarray | None = None
    duplicated: np.ndarray | None = None


class Mailbox:
    """Latest value per link ``(B, N, S)`` of ``fields``, and the pending copies (:mod:`._kernels` has the layout
    and the loops that take and post copies; copies used at a tick arrive after the previous tick read the mailbox,
    so none is overwritten before use during the run, only the ones drained after the last tick).

    A pending copy is its sender's tick only; its values are read when it arrives from ``history``, the senders'
    values by tick (a ring the engine writes every tick, or the leader's whole track)."""

    def __init__(self, fields: tuple[str, ...], shape: tuple[int, int, int], ring: int, history: np.ndarray,
                 src: np.ndarray, sender_alive: np.ndarray) -> None:
        self.fields, self.ring, self.history = fields, ring, history
        self.src = np.ascontiguousarray(src, dtype=np.int64)
        self.sender_alive = sender_alive  # (B, senders): the engine clears a sender that diverged, in place
        self.held = np.full(shape, -1, dtype=np.int64)  # sender's tick of the value held, -1 none
        self.values = np.zeros((len(fields), *shape, history.shape[-1]))
        self.pending = np.full((ring, *shape), -1, dtype=np.int64)
        self.crowd = np.zeros((ring, *shape), dtype=np.int64)
        self.use_of = np.full((2, ring, *shape), -1, dtype=np.int64)
        self.arrival = np.zeros((2, ring, *shape))
        self.counts = np.zeros((5, *shape), dtype=np.int64)

    received = property(lambda self: self.counts[0])
    stale = property(lambda self: self.counts[1])
    overwritten = property(lambda self: self.counts[2])
    expired = property(lambda self: self.counts[3])
    closed = property(lambda self: self.counts[4])

    @property
    def heard(self) -> np.ndarray:
        return self.held >= 0

    @property
    def arrays(self) -> tuple[np.ndarray, ...]:
        """``(held, values, pending, crowd, use_of, arrival, counts, history, src, sender_alive)``: the mailbox as
        :mod:`._kernels` takes it."""
        return (self.held, self.values, self.pending, self.crowd, self.use_of, self.arrival, self.counts,
                self.history, self.src, self.sender_alive)

    @property
    def in_flight(self) -> tuple[np.ndarray, ...]:
        """``(pending, crowd, use_of, arrival)``: what :func:`._kernels.post` writes."""
        return self.pending, self.crowd, self.use_of, self.arrival

    def drain(self, k: int, alive: np.ndarray) -> None:
        """After the last tick ``k - 1``: deliver every copy still in flight (the agent runner's scheduler runs
        dry); a copy replacing one no tick used counts as ``overwritten``."""
        _kernels.drain(k, self.arrays, alive)
