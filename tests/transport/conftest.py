"""Fixtures for the transport tests: one network of connected transports per implementation."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator

import pytest
import pytest_asyncio
from transport_testkit import MemoryNetwork, Network, ZenohNetwork


@pytest_asyncio.fixture(params=["memory", "zenoh"])
async def network(request: pytest.FixtureRequest) -> AsyncIterator[Network]:
    """A :class:`Network` of the requested kind on the running loop."""
    loop = asyncio.get_running_loop()
    net: Network = MemoryNetwork(loop) if request.param == "memory" else ZenohNetwork(loop)
    try:
        yield net
    finally:
        net.close_all()
