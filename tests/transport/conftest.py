"""Fixtures for the transport tests: one network of connected transports per implementation."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator

import pytest
import pytest_asyncio
from transport_testkit import FaultyNetwork, MemoryNetwork, Network, SharedZenohNetwork, ZenohNetwork

_NETWORKS = {"memory": MemoryNetwork, "faulty": FaultyNetwork, "zenoh": ZenohNetwork,
             "zenoh-shared": SharedZenohNetwork}


@pytest_asyncio.fixture(params=list(_NETWORKS))
async def network(request: pytest.FixtureRequest) -> AsyncIterator[Network]:
    """A :class:`Network` of the requested kind on the running loop."""
    loop = asyncio.get_running_loop()
    net: Network = _NETWORKS[request.param](loop)
    try:
        yield net
    finally:
        net.close_all()
