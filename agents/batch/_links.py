"""Per-link mailboxes and fault draws as arrays: the batched form of :mod:`lftrack.transport.faults`.

Links of one kind (follower → follower, or leader → follower) are laid out as ``(B, N, S)``: run ``b``,
receiver ``i``, slot ``s`` (the ``s``-th sender of ``i``). A :class:`Mailbox` holds the latest value per link
(``held`` = the sender's tick index, ``-1`` not heard) and a ring of pending deliveries, one entry per
``(use tick, link)`` (two copies of one link used at the same tick: the newer is kept and the pair counted
as ``overwritten``, whatever their order of arrival within the tick); :class:`LinkDraws` decides, per tick,
which links send and after how many ticks the copy is used, with the semantics of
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

__all__ = ["MAX_DELAY_S", "LinkDraws", "LinkSet", "Mailbox", "use_after"]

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
        self.fixed_after: np.ndarray | int = int(fixed.flat[0]) if fixed.size and np.all(fixed == fixed.flat[0]) \
            else fixed
        self.bad = np.zeros(shape, dtype=bool)
        self._rngs = [np.random.default_rng(s) for s in seeds]
        self.counts = {k: np.zeros(shape, dtype=np.int64) for k in ("offered", "lost", "partitioned", "duplicated")}
        self._block: dict[str, np.ndarray] = {}
        self._normal: np.ndarray | None = None
        self._i = _BLOCK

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

    def _draws(self) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        """This tick's uniforms ``(B, N, S)`` per purpose (and normals ``(2, B, N, S)``), from per-run blocks."""
        if self._i >= _BLOCK:
            shape = self.const.shape[1:]
            names = self._needed()
            stacked = np.empty((_BLOCK, len(names), len(self._rngs), *shape))
            for b, rng in enumerate(self._rngs):  # each run its own stream: independent of the batch's make-up
                stacked[:, :, b] = rng.random((_BLOCK, len(names), *shape))
            self._block = {name: stacked[:, j] for j, name in enumerate(names)}
            if self.normal:
                self._normal = np.stack([rng.standard_normal((_BLOCK, 2, *shape)) for rng in self._rngs], axis=2)
            self._i = 0
        i = self._i
        self._i += 1
        return {k: v[i] for k, v in self._block.items()}, None if self._normal is None else self._normal[i]

    def _delay(self, u: np.ndarray, jit: np.ndarray, z: np.ndarray | None) -> np.ndarray:
        d = self.const
        if self.uniform:
            d = np.where(self.family == 1, self.a + (self.b - self.a) * u, d)
        if z is not None:
            d = np.where(self.family == 2, self.a + self.b * z, d)
            d = np.where(self.family == 3, np.exp(self.a + self.b * z), d)
        d = np.maximum(d + self.jitter * (2.0 * jit - 1.0), 0.0)
        return use_after(np.minimum(d, MAX_DELAY_S), self.rate)

    def plan(self, t: float, sending: np.ndarray) -> tuple[np.ndarray, np.ndarray | int, np.ndarray | None]:
        """Which of the ``sending`` links ``(B, N, S)`` deliver, after how many ticks, and which send a second copy.

        Returns ``(delivered, after, after2 or None)``; ``after2 > 0`` where a duplicate leaves. Counts what it
        did in :attr:`counts` (per link: offered, lost, partitioned, duplicated)."""
        self.counts["offered"] += sending
        if not (self.random_delay or self.lossy or self.dups or self.windows):
            return sending, self.fixed_after, None
        u, z = self._draws()
        after = self._delay(u["delay"], u["jitter"], None if z is None else z[0]) if self.random_delay \
            else self.fixed_after
        delivered = sending
        cut = None
        for start, end, links in self.windows:
            if start <= t < end:
                cut = links if cut is None else cut | links
        if cut is not None:
            cut = cut & sending
            self.counts["partitioned"] += cut
            delivered = delivered & ~cut
        if self.lossy:
            if self.bursts:
                p_gb, p_bg, good, bad_loss = self.ge_p
                p = np.where(self.ge, np.where(self.bad, bad_loss, good), self.p_loss)
                step = np.where(self.bad, u["chain"] >= p_bg, u["chain"] < p_gb)
                self.bad = np.where(self.ge & sending, step, self.bad)
            else:
                p = self.p_loss
            lost = (u["loss"] < p) & delivered
            self.counts["lost"] += lost
            delivered = delivered & ~lost
        after2 = None
        if self.dups:
            dup = delivered & (u["dup"] < self.p_dup)
            if dup.any():
                self.counts["duplicated"] += dup
                after2 = np.where(dup, self._delay(u["delay2"], u["jitter2"], None if z is None else z[1]), 0)
        if not isinstance(after, int):
            after = np.broadcast_to(after, sending.shape)
        return delivered, after, after2


class Mailbox:
    """Latest value per link ``(B, N, S)`` of ``fields`` (each value of shape ``(dim,)``), and pending copies."""

    def __init__(self, fields: tuple[str, ...], shape: tuple[int, int, int], dim: int, ring: int) -> None:
        self.fields, self.ring = fields, ring
        self.held = np.full(shape, -1, dtype=np.int64)  # sender's tick of the value held, -1 none
        self.values = {q: np.zeros((*shape, dim)) for q in fields}
        self.pending = np.full((ring, *shape), -1, dtype=np.int64)
        self.pending_values = {q: np.zeros((ring, *shape, dim)) for q in fields}
        self.received = np.zeros(shape, dtype=np.int64)
        self.stale = np.zeros(shape, dtype=np.int64)
        self.overwritten = np.zeros(shape, dtype=np.int64)
        self.expired = np.zeros(shape, dtype=np.int64)
        self.ordered = False  # copies arrive in send order (no random delay, no duplicates): none is stale

    @property
    def heard(self) -> np.ndarray:
        return self.held >= 0

    def arrive(self, k: int) -> None:
        """Deliver the copies used at tick ``k``: kept where newer than the value held.

        Copies used at a tick arrive after the previous tick read the mailbox, so none is overwritten before use
        during the run (only the ones drained after the last tick); with in-order links (:attr:`ordered`) none is
        stale either, and those counts are skipped."""
        slot = k % self.ring
        pend = self.pending[slot]
        newer = pend > self.held
        if not self.ordered:
            self.stale += (pend >= 0) & ~newer
        if newer.any():
            self.received += newer
            np.copyto(self.held, pend, where=newer)
            for q in self.fields:
                np.copyto(self.values[q], self.pending_values[q][slot], where=newer[..., None])
        pend.fill(-1)

    def drain(self, k: int) -> None:
        """After the last tick ``k - 1``: deliver every copy still in flight (the agent runner's scheduler runs
        dry); a copy replacing one no tick used counts as ``overwritten``."""
        unused = np.zeros(self.held.shape, dtype=bool)
        for j in range(k, k + self.ring):
            before = self.received.copy()
            self.arrive(j)
            newer = self.received > before
            self.overwritten += newer & unused
            unused |= newer

    def expire(self, k: int, t: np.ndarray, max_age: float) -> None:
        """Drop values older than ``max_age`` (``runtime.max_age``): not heard until a newer copy arrives."""
        old = self.heard & (t[k] - t[np.maximum(self.held, 0)] > max_age)
        self.expired += old
        self.held = np.where(old, -1, self.held)

    def post(self, k: int, values: dict[str, np.ndarray], delivered: np.ndarray, after: np.ndarray | int) -> None:
        """Copies sent at tick ``k`` (``values[q]`` of shape ``(B, N, S, dim)``) used ``after`` ticks later
        (an int: the same for every link)."""
        if isinstance(after, int):
            slot = (k + after) % self.ring
            pend = self.pending[slot]
            if not self.ordered:  # in-order links post one copy per slot: nothing to overwrite
                self.overwritten += delivered & (pend >= 0)
            np.copyto(pend, k, where=delivered)
            for q in self.fields:
                np.copyto(self.pending_values[q][slot], values[q], where=delivered[..., None])
            return
        if not delivered.any():
            return
        where = np.nonzero(delivered)
        slots = (k + after[where]) % self.ring
        self.overwritten[where] += self.pending[(slots, *where)] >= 0
        self.pending[(slots, *where)] = k
        for q in self.fields:
            v = values[q]
            self.pending_values[q][(slots, *where)] = np.broadcast_to(v, (*delivered.shape, v.shape[-1]))[where]
