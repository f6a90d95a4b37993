"""A real agent process over Zenoh: bad packets are rejected and counted, and never stop it."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lftrack import scenarios
from lftrack.agents.runtime.telemetry import read_records
from lftrack.agents.testing.soundness import tick_accounting
from lftrack.transport import keys
from lftrack.transport.wire import Message, encode
from lftrack.transport.zenoh_link import ZenohOptions, ZenohTransport, free_tcp_endpoint

pytestmark = [pytest.mark.integration, pytest.mark.asyncio]

RUN = "rejects"


async def test_non_neighbour_key_mismatch_and_garbage_are_rejected(tmp_path: Path) -> None:
    endpoint = free_tcp_endpoint()
    t0, duration, speed = time.time() + 2.0, 4.0, 1.0
    proc = subprocess.Popen(
        [sys.executable, "-m", "lftrack", "agent", "--scenario", "paper-first-order", "--id", "f2", "--run", RUN,
         "--listen", endpoint, "--out", str(tmp_path), "--t0", repr(t0), "--duration", repr(duration),
         "--speed", repr(speed)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        transport = ZenohTransport.open(ZenohOptions(connect=[endpoint]), asyncio.get_running_loop())
        run = keys.data_run_id(RUN, t0)  # the estimate streams of the agent's start
        try:
            await asyncio.sleep(max(0.0, t0 + 0.5 - time.time()))  # the agent is ticking
            value = {"u0_hat": np.zeros(1), "x0_hat": np.zeros(1)}
            for seq in range(5):
                # f4 is not a neighbour of f2 (ring 1-2-3-4-5)
                transport.publish(keys.data_key(run, "f4", "f2"), encode(Message(run, "f4", "f2", seq, 0.0, value)))
                # the key says f3, the payload says f1
                transport.publish(keys.data_key(run, "f3", "f2"), encode(Message(run, "f1", "f2", seq, 0.0, value)))
                transport.publish(keys.data_key(run, "f1", "f2"), b"\xc1garbage" * seq)
                await asyncio.sleep(0.05)
        finally:
            transport.close()
        out, _ = await asyncio.to_thread(proc.communicate, timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out.decode()
    records = read_records(tmp_path / "f2.telemetry")
    stats = next(r for r in records if r["k"] == "stats")
    assert stats["rejected"].get("not_neighbour") == 5
    assert stats["rejected"].get("key_mismatch") == 5
    assert stats["rejected"].get("malformed", 0) + stats["rejected"].get("oversize", 0) == 5
    assert "f4" not in stats["received"]
    # it kept ticking through the attack: every slot from the start to the end ticked or counted missed (on a
    # loaded machine many are missed: a share of ticked slots is a benchmark, not a property)
    rate = scenarios.load("paper-first-order").runtime.rate_of("f2")
    [(ticked, missed, first, last)] = tick_accounting(records, rate)
    assert first <= 1 and last >= 0.9 * duration * rate, (first, last)
    assert ticked + missed >= last - first, (ticked, missed, first, last)
    assert b"rejected" in out  # logged, once per reason per interval
