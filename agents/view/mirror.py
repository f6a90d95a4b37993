"""``lftrack view --run ID``: a running run's telemetry, mirrored from Zenoh into a folder the view follows.

The view needs no access to the run's disk: it subscribes to the agents' telemetry streams
(:class:`~lftrack.agents.runtime.collect.TelemetryStreams`, the collector's own reassembly, into ``.stream/``) and
copies each agent's contiguous prefix, append-only, to ``agents/<agent>.telemetry``, which
:class:`~lftrack.agents.view.source.ViewSource` tails as it tails a local run. A view that joins late, or misses
chunks, asks the agents' queryables for the holes every :data:`FILL_INTERVAL_S` (bounded per round), so it shows
the run from its start. It never releases lingering agents: that is the collector's call.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import time
from pathlib import Path
from typing import Any

from lftrack.agents.rundir import scenario_record
from lftrack.agents.runtime.collect import TelemetryStreams
from lftrack.agents.runtime.telemetry_stream import fill_holes
from lftrack.scenarios import Scenario
from lftrack.transport import keys

__all__ = ["FILL_INTERVAL_S", "RunMirror"]

_log = logging.getLogger("lftrack.view")

COPY_INTERVAL_S = 0.25  # wall seconds between two copies of the new contiguous bytes
FILL_INTERVAL_S = 2.0  # wall seconds between two rounds of asking the agents for holes
FILL_QUERIES = 8  # queries per agent and round (each at most MAX_REPLY_BYTES)
FILL_TIMEOUT_S = 2.0  # per query


class RunMirror:
    """The telemetry of ``run`` (agents of ``scenario``) mirrored into ``folder`` (see the module docstring)."""

    def __init__(self, scenario: Scenario, run: str, folder: Path) -> None:
        self.scenario, self.run = scenario, keys.validate_run_id(run)
        self.folder = Path(folder)
        (self.folder / "agents").mkdir(parents=True, exist_ok=True)
        record = {**scenario_record(scenario), "mirror_of_run": run}
        (self.folder / "scenario.json").write_text(json.dumps(record, indent=2) + "\n")
        self.copied = dict.fromkeys(scenario.agent_ids, 0)  # bytes copied to agents/<agent>.telemetry
        self.streams: TelemetryStreams | None = None

    def copy_new(self) -> int:
        """Append what became contiguous since the last copy to every agent's file; returns the bytes copied."""
        assert self.streams is not None
        total = 0
        for agent, assembler in self.streams.assemblers.items():
            path = self.folder / "agents" / f"{agent}.telemetry"
            top, done = assembler.prefix(), self.copied[agent]
            cut = assembler.take_rewritten()
            if cut is not None and cut < done:  # a restarted agent rewrote its file from there (its torn tail)
                os.truncate(path, cut)  # as the agent did (the view's tail reads on from its last whole record)
                self.copied[agent] = done = cut
            if top <= done:
                continue
            with open(path, "ab") as f:
                f.write(assembler.read(done, top))
            self.copied[agent] = top
            total += top - done
        return total

    async def fill(self, fetch: Any) -> None:
        """Ask every agent, at once, for what its stream lacks: holes (dropped chunks), and while no end came what
        lies past the last byte seen (the part before a late join, a run that is already over)."""
        assert self.streams is not None

        async def one(agent: str, assembler: Any) -> None:
            if assembler.holes() or not assembler.stats.ended:
                await fill_holes(assembler, fetch, keys.files_key(self.run, agent), timeout=FILL_TIMEOUT_S,
                                 max_queries=FILL_QUERIES, final=False)  # the run may go on

        await asyncio.gather(*(one(a, s) for a, s in self.streams.assemblers.items()))

    async def follow(self, transport: Any, *, until: asyncio.Event | None = None) -> None:
        """Mirror until cancelled (or ``until`` is set), on ``transport``'s loop; closes the streams at the end."""
        self.streams = TelemetryStreams(transport, self.run, self.scenario.agent_ids, self.folder / ".stream")
        last_fill = -float("inf")
        try:
            while until is None or not until.is_set():
                self.copy_new()
                if time.monotonic() - last_fill >= FILL_INTERVAL_S:
                    last_fill = time.monotonic()
                    await self.fill(transport.fetch)
                    self.copy_new()
                await asyncio.sleep(COPY_INTERVAL_S)
        finally:
            stats = self.streams.close()
            _log.debug("mirror of %s: %s", self.run, stats)

