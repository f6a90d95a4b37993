"""Helpers shared by the transport tests: networks of connected transports and a recording handler.

A plain module (not a package: a ``tests/transport/__init__.py`` would make pytest import this
directory as a package named ``transport`` and shadow the real one).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from contextlib import suppress
from typing import Any, Protocol

from lftrack.transport.base import Transport
from lftrack.transport.memory import MemoryBus

__all__ = ["FaultyNetwork", "MemoryNetwork", "Network", "Recorder", "SharedZenohNetwork", "ZenohNetwork"]


class Network(Protocol):
    """Opens transports that can all reach each other; closes the leftovers at teardown."""

    kind: str

    def open(self) -> Transport: ...

    def close_all(self) -> None: ...


class MemoryNetwork:
    kind = "memory"

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._bus = MemoryBus(loop)
        self._opened: list[Transport] = []

    def open(self) -> Transport:
        transport = self._bus.connect(f"t{len(self._opened)}")
        self._opened.append(transport)
        return transport

    def close_all(self) -> None:
        for transport in self._opened:
            transport.close()


class FaultyNetwork:
    """Memory transports behind :class:`FaultyTransport` with a 2 ms delay on every data link (no loss): a
    fault layer must keep the contract, only later."""

    kind = "faulty"

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        from lftrack.transport.faults import Constant, FaultModel, LinkFaults

        self._loop = loop
        self._bus = MemoryBus(loop)
        self._model = FaultModel(default=LinkFaults(delay=Constant(0.002)))
        self._opened: list[Transport] = []

    def open(self) -> Transport:
        from lftrack.transport.faults import FaultyTransport

        transport = FaultyTransport(self._bus.connect(f"t{len(self._opened)}"), self._model, self._loop,
                                    self._loop.time, seed=len(self._opened))
        self._opened.append(transport)
        return transport

    def close_all(self) -> None:
        for transport in self._opened:
            transport.close()


class ZenohNetwork:
    """Peers on loopback, explicit tcp endpoints, no multicast; each new peer dials all others."""

    kind = "zenoh"

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        from lftrack.transport.zenoh_link import ZenohOptions, ZenohTransport, free_tcp_endpoint

        self._loop = loop
        self._options, self._cls, self._free = ZenohOptions, ZenohTransport, free_tcp_endpoint
        self._endpoints: list[str] = []
        self._opened: list[Transport] = []

    def open(self) -> Transport:
        endpoint = self._free()
        options = self._options(listen=[endpoint], connect=list(self._endpoints))
        transport = self._cls.open(options, self._loop)
        self._endpoints.append(endpoint)
        self._opened.append(transport)
        return transport

    def close_all(self) -> None:
        for transport in self._opened:
            transport.close()


class SharedZenohNetwork:
    """Shares of ONE zenoh session (``ZenohTransport.share``), as an agent host gives its agents: the contract
    must hold between them as between sessions (delivery within the session, tokens per share)."""

    kind = "zenoh-shared"

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        from lftrack.transport.zenoh_link import ZenohOptions, ZenohTransport, free_tcp_endpoint

        self._session = ZenohTransport.open(ZenohOptions(listen=[free_tcp_endpoint()]), loop)
        self._opened: list[Transport] = []

    def open(self) -> Transport:
        transport = self._session.share()
        self._opened.append(transport)
        return transport

    def close_all(self) -> None:
        for transport in self._opened:
            transport.close()
        self._session.close()


class Recorder:
    """A handler that records its calls and lets a test await a condition on them."""

    def __init__(self) -> None:
        self.calls: list[tuple[Any, ...]] = []
        self._changed = asyncio.Event()

    def __call__(self, *args: Any) -> None:
        self.calls.append(args)
        self._changed.set()

    async def wait(
        self, condition: Callable[[list[tuple[Any, ...]]], bool], timeout: float = 5.0, *, poke: Any = None
    ) -> None:
        """Wait until ``condition(calls)``; call ``poke()`` every 20 ms meanwhile (e.g. republish)."""
        async with asyncio.timeout(timeout):
            while not condition(self.calls):
                if poke is not None:
                    poke()
                self._changed.clear()
                with suppress(TimeoutError):  # the 20 ms poke period elapsed
                    await asyncio.wait_for(self._changed.wait(), 0.02 if poke is not None else None)
