"""Per-link fault state: seeded random streams, the Gilbert–Elliott chain, counters and events.

:class:`FaultInjector` decides, for each message offered on ``src -> dst``, which copies leave and with
which delays (:meth:`FaultInjector.plan`). It never touches a transport;
:class:`~lftrack.transport.faults.FaultyTransport` does the scheduling. See :mod:`lftrack.transport.faults`
for the model and the seeding rules.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import numpy as np

from lftrack.transport._fault_model import Constant, FaultModel, GilbertElliott, LinkFaults

__all__ = ["FaultInjector", "FaultStatistics", "link_seed"]

_BLOCK = 256  # draws fetched from a generator at once (numpy's per-call cost dominates single draws)
_PURPOSES = {"delay": 1, "jitter": 2, "loss": 3, "chain": 4, "duplicate": 5}
_KINDS = ("lost", "partitioned", "duplicated", "reordered", "delayed", "closed")


class FaultStatistics(NamedTuple):
    """Counters of the faults injected so far (immutable snapshot)."""

    offered: int  # data messages handed to the faulty transports
    forwarded: int  # copies passed on to the network (after loss and partitions, duplicates included)
    lost: int  # dropped by the loss law (Bernoulli or Gilbert–Elliott)
    partitioned: int  # dropped because a partition window cut the link
    duplicated: int  # extra copies sent
    reordered: int  # copies scheduled to arrive before an earlier-sent copy on the same link
    delayed: int  # copies sent with a delay > 0
    closed: int  # copies dropped because the sender closed while they were in flight


def _stable_hash(text: str) -> int:
    return int.from_bytes(hashlib.blake2b(text.encode(), digest_size=8).digest(), "little")


def link_seed(seed: int, purpose: str, src: str, dst: str) -> np.random.SeedSequence:
    """The seed sequence of one random stream of ``src -> dst`` (stable across processes and versions)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"a fault seed is an integer >= 0, got {seed!r}")
    return np.random.SeedSequence([seed, _PURPOSES[purpose], _stable_hash(src), _stable_hash(dst)])


class _Stream:
    """Buffered draws: :meth:`next` returns one Python float, refilling ``_BLOCK`` at a time."""

    __slots__ = ("_buf", "_draw", "_i")

    def __init__(self, draw: Callable[[int], np.ndarray]) -> None:
        self._draw, self._buf, self._i = draw, [], 0

    def next(self) -> float:
        i = self._i
        if i >= len(self._buf):
            self._buf, i = self._draw(_BLOCK).tolist(), 0
        self._i = i + 1
        return self._buf[i]


class _Link:
    """State of one directed link."""

    def __init__(self, seed: int, src: str, dst: str, faults: LinkFaults,
                 windows: tuple[tuple[float, float], ...]) -> None:
        self.name, self.faults, self.windows = f"{src}->{dst}", faults, windows
        self.counts = dict.fromkeys(_KINDS, 0)
        self.last_arrival = -np.inf
        self.bad = False

        def rng(purpose: str) -> np.random.Generator:
            return np.random.default_rng(link_seed(seed, purpose, src, dst))

        law, jitter = faults.delay, faults.jitter
        self.fixed_delay: float | None = law.value if isinstance(law, Constant) and jitter == 0 else None
        if self.fixed_delay is None:
            r_delay, r_jitter = rng("delay"), rng("jitter")
            self.delay = _Stream(lambda n: np.maximum(law.sample(r_delay, n) + r_jitter.uniform(-jitter, jitter, n),
                                                      0.0))
        loss = faults.loss
        self.ge = loss if isinstance(loss, GilbertElliott) else None
        self.p_loss = 0.0 if self.ge is not None else loss.p
        self.loss = _Stream(rng("loss").random) if self.ge is not None or self.p_loss > 0 else None
        self.chain = _Stream(rng("chain").random) if self.ge is not None else None
        self.p_dup = faults.duplicate
        self.dup = _Stream(rng("duplicate").random) if self.p_dup > 0 else None

    def next_delay(self) -> float:
        return self.fixed_delay if self.fixed_delay is not None else self.delay.next()

    def lose(self) -> bool:
        """One loss decision (and, for Gilbert–Elliott, one chain step after it)."""
        if self.loss is None:
            return False
        u = self.loss.next()
        ge = self.ge
        if ge is None:
            return u < self.p_loss
        lost = u < (ge.loss_bad if self.bad else ge.loss_good)
        step = self.chain.next()  # type: ignore[union-attr]
        self.bad = step >= ge.p_bg if self.bad else step < ge.p_gb
        return lost


class FaultInjector:
    """Fault decisions and counters for every link of a run, shared by the transports that use it."""

    def __init__(self, model: FaultModel, *, seed: int, clock: Callable[[], float],
                 events: Callable[[dict[str, Any]], None] | None = None) -> None:
        link_seed(seed, "delay", "a", "b")  # validate the seed now, not at the first message
        self.model, self.seed, self.clock, self.events = model, seed, clock, events
        self._links: dict[tuple[str, str], _Link] = {}
        self._offered = self._forwarded = 0

    def _link(self, src: str, dst: str) -> _Link:
        link = self._links.get((src, dst))
        if link is None:
            link = self._links[(src, dst)] = _Link(self.seed, src, dst, self.model.link(src, dst),
                                                   self.model.windows(src, dst))
        return link

    def is_clean(self, src: str, dst: str) -> bool:
        """Whether ``src -> dst`` is fault-free for the whole run (messages may bypass :meth:`plan`)."""
        link = self._link(src, dst)
        return link.faults.clean and not link.windows

    def pass_clean(self) -> None:
        """Count a message on a clean link that bypassed :meth:`plan`."""
        self._offered += 1
        self._forwarded += 1

    def _report(self, link: _Link, kind: str, t: float, **extra: Any) -> None:
        link.counts[kind] += 1
        if self.events is not None:
            self.events({"t": t, "link": link.name, "kind": kind, **extra})

    def plan(self, src: str, dst: str) -> list[float]:
        """Delays (simulated seconds) of the copies of one message on ``src -> dst``; empty = dropped."""
        link = self._link(src, dst)
        t = self.clock()
        self._offered += 1
        first = link.next_delay()  # every random draw happens whatever the outcome (common random numbers)
        bad = link.bad
        lost = link.lose()
        dup = link.dup is not None and link.dup.next() < link.p_dup
        second = link.next_delay() if dup else 0.0
        if any(start <= t < end for start, end in link.windows):
            self._report(link, "partitioned", t)
            return []
        if lost:
            self._report(link, "lost", t, **({"state": "bad" if bad else "good"} if link.ge else {}))
            return []
        delays = [first, second] if dup else [first]
        if dup:
            self._report(link, "duplicated", t)
        for delay in delays:
            arrival = t + delay
            if arrival < link.last_arrival:
                self._report(link, "reordered", t, delay=delay)
            else:
                link.last_arrival = arrival
            if delay > 0:
                link.counts["delayed"] += 1
        self._forwarded += len(delays)
        return delays

    def count_closed(self, src: str, dst: str) -> None:
        """A copy in flight was dropped because its sender closed."""
        self._report(self._link(src, dst), "closed", self.clock())

    def statistics(self) -> FaultStatistics:
        totals = {kind: sum(link.counts[kind] for link in self._links.values()) for kind in _KINDS}
        return FaultStatistics(self._offered, self._forwarded - totals["closed"], **totals)

    def link_statistics(self) -> Mapping[str, Mapping[str, int]]:
        """Non-zero counters per link ``"src->dst"``."""
        return {link.name: {k: n for k, n in link.counts.items() if n}
                for _, link in sorted(self._links.items()) if any(link.counts.values())}
