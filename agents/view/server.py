"""Serve the live view of a run directory on a local port (Bokeh server; its browser assets ship in the wheel).

:func:`serve` blocks until SIGINT/SIGTERM (``lftrack view``); :func:`start_in_thread` runs the same server on
a daemon thread of its own event loop, for ``lftrack run --view``. Nothing opens a browser: the URL is printed.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Awaitable, Callable
from functools import partial
from pathlib import Path
from typing import Any

__all__ = ["ViewServer", "free_port", "serve", "start_in_thread"]


def free_port(address: str = "127.0.0.1") -> int:
    from lftrack.transport.zenoh_link import free_port as free  # outside the ephemeral range: see there

    return free(address)


class ViewServer:
    """A Bokeh server of the view of ``run_dir`` at ``http://address:port/``."""

    def __init__(self, run_dir: Path, *, address: str = "127.0.0.1", port: int = 0,
                 telemetry: Path | None = None) -> None:
        self.run_dir, self.address = Path(run_dir).resolve(), address
        self.telemetry = None if telemetry is None else Path(telemetry).resolve()
        self.port = port or free_port(address)
        self._server: Any = None

    @property
    def url(self) -> str:
        host = "localhost" if self.address in ("127.0.0.1", "0.0.0.0", "::") else self.address
        return f"http://{host}:{self.port}/"

    def start(self) -> None:
        """Listen (on the running asyncio loop's thread)."""
        from bokeh.application import Application
        from bokeh.application.handlers.function import FunctionHandler
        from bokeh.server.server import Server

        from lftrack.agents.view.app import build_document

        app = Application(FunctionHandler(partial(build_document, run_dir=self.run_dir, telemetry=self.telemetry)))
        origins = [f"{h}:{self.port}" for h in ("localhost", "127.0.0.1", self.address)]
        self._server = Server({"/": app}, address=self.address, port=self.port, allow_websocket_origin=origins,
                              num_procs=1, check_unused_sessions_milliseconds=5000,
                              unused_session_lifetime_milliseconds=15000)
        self._server.start()

    def stop(self) -> None:
        if self._server is not None:
            with contextlib.suppress(Exception):  # stopping a server whose loop is gone: nothing left to stop
                self._server.stop()
            self._server = None


def serve(run_dir: Path, *, address: str = "127.0.0.1", port: int = 0, telemetry: Path | None = None,
          on_ready: Any = None, also: Callable[[], Awaitable[None]] | None = None) -> None:
    """Serve until cancelled (SIGINT/SIGTERM): ``lftrack view``; ``also()`` runs beside the server on its loop
    (the mirror of ``lftrack view --run``), and its failure ends the serving."""
    server = ViewServer(run_dir, address=address, port=port, telemetry=telemetry)

    async def main() -> None:
        server.start()
        if on_ready is not None:
            on_ready(server.url)
        try:
            await (also() if also is not None else asyncio.Event().wait())
            await asyncio.Event().wait()
        finally:
            server.stop()

    from lftrack.agents.runtime.launch import interruptible

    async def run() -> None:
        await interruptible(main())

    asyncio.run(run())


def start_in_thread(run_dir: Path, *, address: str = "127.0.0.1", port: int = 0) -> ViewServer:
    """Start the server on a daemon thread with its own event loop; returns once it listens."""
    server = ViewServer(run_dir, address=address, port=port)
    ready = threading.Event()
    failed: list[BaseException] = []

    def run() -> None:
        loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        try:
            server.start()
        except BaseException as exc:  # reported to the caller below
            failed.append(exc)
            ready.set()
            return
        ready.set()
        loop.run_forever()

    threading.Thread(target=run, name="lftrack-view", daemon=True).start()
    ready.wait(30.0)
    if failed:
        raise RuntimeError(f"the live view could not start on {server.address}:{server.port}: {failed[0]}")
    return server
