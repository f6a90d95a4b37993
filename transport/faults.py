"""The fault model of a run and :class:`FaultyTransport`, which applies it on the sending side.

Per directed link ``src -> dst`` (a default plus ``src``/``dst`` overrides, ``"*"`` matching any agent):

- **delay**: :class:`Constant`, :class:`Uniform`, :class:`Normal` or :class:`LogNormal`, plus a uniform
  **jitter** in ``[-jitter, +jitter]``; the sum is clipped at 0. Every copy is scheduled on its own, so
  copies overtake each other (reordering) whenever the delays allow it;
- **loss**: :class:`Bernoulli` or :class:`GilbertElliott` (two-state bursts, one chain step per message);
- **duplicate**: probability of sending a second copy (with its own delay);
- **partitions**: :class:`Partition` windows ``[start, end)`` in simulated seconds that cut listed links
  (both directions unless ``directed``) or every link between different ``groups``; checked at send time.

Per agent (applied by the runners, exposed here): :class:`Crash` (``at``, optional ``restart``,
``resume`` or fresh) and a clock offset in seconds.

Randomness: every link has its own streams, derived from ``(seed, purpose, src, dst)`` through
:class:`numpy.random.SeedSequence` and a stable BLAKE2 hash of the names (never ``hash()``), so a run
can be repeated exactly and one link's draws do not depend on the traffic of others. Delay, loss and
duplication draw from separate streams, one draw per message whatever the parameters, so grid cells
with the same seed share their random numbers.

Delay rule: a message sent at ``t_s`` with delay ``D`` is handed on at ``t_s + D -`` :data:`DELIVERY_LEAD`, so a
receiver uses it at its first tick at or after ``t_s + D`` (within the lead, 1 ms): a delay of exactly ``m``
ticks is used after exactly ``m`` ticks (for ticks slower than 1 kHz), never ``m`` or ``m + 1`` by rounding. A
message is never used at the tick of its own send time (``D = 0`` and ``D`` of one tick both cost one tick).
Real runs add the network's own latency on top, which the lead also absorbs while it is below 1 ms (simulated).

Time bases: delays, windows and event stamps are simulated seconds (``clock()``); ``scheduler`` runs
in its own base and ``time_scale`` converts (scheduler seconds per simulated second: ``1`` for the
virtual runner, ``1 / speed`` for an asyncio loop running at ``speed``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np

from lftrack.transport._fault_link import FaultInjector, FaultStatistics
from lftrack.transport._fault_model import (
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
from lftrack.transport.base import Handler, Scheduler, TokenHandler, Transport, TransportStatistics
from lftrack.transport.errors import ClosedTransportError, InvalidKeyError
from lftrack.transport.keys import parse_data_key

__all__ = [
    "DELIVERY_LEAD",
    "Bernoulli",
    "Constant",
    "Crash",
    "Delay",
    "FaultInjector",
    "FaultModel",
    "FaultStatistics",
    "FaultyTransport",
    "GilbertElliott",
    "LinkFaults",
    "LinkRule",
    "LogNormal",
    "Loss",
    "Normal",
    "Partition",
    "Uniform",
    "fault_seed",
]

EventSink = Callable[[dict[str, Any]], None]
DELIVERY_LEAD = 1e-3  # simulated s: a delayed copy is handed on this much before t_s + D (see the delay rule)


@dataclass(slots=True)
class _KeyInfo:
    link: tuple[str, str] | None  # (src, dst) for a data key, None for anything else
    clean: bool = False  # a data key whose link is fault-free for the whole run


class FaultyTransport:
    """A :class:`~lftrack.transport.base.Transport` that applies ``model`` to what ``inner`` publishes on data keys.

    Data keys are ``lftrack/<run>/<src>/<dst>``; liveliness and other keys pass through untouched.
    ``statistics()`` counts what was offered to the faulty links; :meth:`fault_statistics` counts the faults.
    Give several transports the same ``injector`` to share link state and counters (e.g. across an
    agent's restart, or for run-wide totals); otherwise one is made from ``model``, ``seed`` and ``events``.
    """

    def __init__(self, inner: Transport, model: FaultModel, scheduler: Scheduler, clock: Callable[[], float],
                 seed: int, events: EventSink | None = None, *, time_scale: float = 1.0,
                 injector: FaultInjector | None = None) -> None:
        if not time_scale > 0:
            raise ValueError(f"time_scale (scheduler seconds per simulated second) must be > 0, got {time_scale}")
        self.inner, self.model, self.scheduler = inner, model, scheduler
        self.injector = injector or FaultInjector(model, seed=seed, clock=clock, events=events)
        self._scale = time_scale
        self._keys: dict[str, _KeyInfo] = {}
        self._closed = False
        self._published = self._bytes_out = 0

    def __repr__(self) -> str:
        return f"<FaultyTransport over {self.inner!r}>"

    def _info(self, key: str) -> _KeyInfo:
        info = self._keys.get(key)
        if info is None:
            try:
                _, src, dst = parse_data_key(key)
                link: tuple[str, str] | None = (src, dst)
            except InvalidKeyError:  # liveliness, control and anything else: not an estimate stream
                link = None
            clean = link is not None and self.injector.is_clean(*link)
            info = self._keys[key] = _KeyInfo(link, clean)
        return info

    def publish(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on ``key`` after the link's faults: maybe never, late, or twice."""
        if self._closed:
            raise ClosedTransportError(f"{self!r} is closed")
        info = self._info(key)
        if info.link is None:
            self.inner.publish(key, payload)  # validates the key
            self._published += 1
            self._bytes_out += len(payload)
            return
        self._published += 1
        self._bytes_out += len(payload)
        if info.clean:
            self.injector.pass_clean()
            self.inner.publish(key, payload)
            return
        for delay in self.injector.plan(*info.link):
            wait = delay - DELIVERY_LEAD
            if wait <= 0.0:
                self.inner.publish(key, payload)
            else:
                self.scheduler.call_later(wait * self._scale, partial(self._forward, info.link, key, payload))

    def _forward(self, link: tuple[str, str], key: str, payload: bytes) -> None:
        try:
            self.inner.publish(key, payload)
        except ClosedTransportError:  # the sender closed (crashed) while the message was in flight
            self.injector.count_closed(*link)

    def reliable_publish(self, key: str, payload: bytes) -> None:
        """Control traffic (e.g. the coordinator's start message): the inner transport's, never faulted."""
        getattr(self.inner, "reliable_publish", self.inner.publish)(key, payload)

    def subscribe(self, key_expr: str, handler: Handler) -> None:
        """Subscribe on the inner transport (faults act on the sending side)."""
        self.inner.subscribe(key_expr, handler)

    def declare_token(self, key: str) -> None:
        """Declare a liveliness token on the inner transport."""
        self.inner.declare_token(key)

    def watch_tokens(self, key_expr: str, handler: TokenHandler) -> None:
        """Watch liveliness tokens on the inner transport."""
        self.inner.watch_tokens(key_expr, handler)

    def statistics(self) -> TransportStatistics:
        """``publish()`` calls accepted here (whatever the faults then did to them); deliveries of the inner
        transport. What the faults did is in :meth:`fault_statistics`."""
        inner = self.inner.statistics()
        return inner._replace(published=self._published, bytes_out=self._bytes_out)

    def fault_statistics(self) -> FaultStatistics:
        """Counters of the injected faults (run-wide when the injector is shared)."""
        return self.injector.statistics()

    def link_statistics(self) -> Mapping[str, Mapping[str, int]]:
        """Injected faults per link ``"src->dst"`` and kind."""
        return self.injector.link_statistics()

    def close(self) -> None:
        """Close the inner transport; messages still in flight from it are dropped and counted."""
        self._closed = True
        self.inner.close()


def fault_seed(seed: int, model: FaultModel) -> int:
    """The seed of a run's link streams: the run's ``seed`` mixed with the scenario's ``[network] seed``.

    Real and virtual runs use it alike, so the same scenario and seed inject the same fault draws."""
    if model.seed is None:
        return seed
    return int(np.random.SeedSequence([seed, model.seed]).generate_state(1, np.uint64)[0] >> 1)
