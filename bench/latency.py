"""Publish → neighbour's mailbox latency through lftrack's stack, next to raw Zenoh ping-pong, same run.

Two processes on loopback, explicit endpoints, no multicast. Both paths are measured as round trips
(one clock, no cross-process clock error) and reported as one-way = RTT / 2:

- raw:       ping ``put`` → pong's zenoh callback re-``put``s the bytes → ping's callback.
- framework: an agent's message is encoded, published through ``ZenohTransport`` (DROP, express),
  delivered to the neighbour's asyncio loop, decoded, checked (``check_envelope``) and stored in a
  ``FollowerCore`` mailbox, which then answers the same way; the ping side decodes the answer.

- codec_in_callback: the framework's decode / check / encode done in the zenoh callback thread, without
  the hop to the asyncio loop (not how agents run: it only splits the framework's cost in two).

Blocks of the three paths alternate so machine noise hits them alike.

    python bench/latency.py [--samples 2000] [--blocks 4] [--json OUT]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from lftrack import scenarios
from lftrack.agents.runtime.agent import cores_for
from lftrack.transport import keys
from lftrack.transport.wire import check_envelope, decode, encode, trusted_message
from lftrack.transport.zenoh_link import ZenohOptions, ZenohTransport, free_tcp_endpoint

RUN = "bench"


def main() -> None:
    args = parse_args()
    if args.role == "pong":
        asyncio.run(pong(args.endpoint))
        return
    endpoint = free_tcp_endpoint()
    pong_proc = subprocess.Popen([sys.executable, __file__, "--role", "pong", "--endpoint", endpoint])
    try:
        result = asyncio.run(ping(endpoint, args.samples, args.blocks))
    finally:
        pong_proc.terminate()
        pong_proc.wait(10)
    paths = {"raw_zenoh": "raw", "codec_in_callback": "hopless", "framework": "framework"}
    table: dict[str, Any] = {
        name: {"p50_us": float(np.percentile(result[k], 50)) / 2e3, "p99_us": float(np.percentile(result[k], 99)) / 2e3,
               "samples": len(result[k])} for name, k in paths.items()}
    table["ratio_p50"] = table["framework"]["p50_us"] / table["raw_zenoh"]["p50_us"]
    print("| path | one-way p50 (µs) | one-way p99 (µs) | samples |\n|---|---|---|---|")
    for name in paths:
        row = table[name]
        print(f"| {name} | {row['p50_us']:.1f} | {row['p99_us']:.1f} | {row['samples']} |")
    print(f"framework / raw median: {table['ratio_p50']:.2f} (target <= 1.5)")
    if args.json:
        Path(args.json).write_text(json.dumps(table, indent=2))


async def pong(endpoint: str) -> None:
    loop = asyncio.get_running_loop()
    transport = ZenohTransport.open(ZenohOptions(listen=[endpoint]), loop)
    core = cores_for(scenarios.load("paper-first-order"), RUN)["f2"]
    session = transport._res.session  # raw path: the same session, zenoh callbacks only
    raw_pub = session.declare_publisher("bench/raw/pong")
    raw_sub = session.declare_subscriber("bench/raw/ping", lambda s: raw_pub.put(s.payload.to_bytes()))
    back = keys.data_key(RUN, "f2", "f1")
    seq = 0
    hopless_pub = session.declare_publisher("bench/hopless/pong")

    def hopless(sample: object) -> None:  # the framework's work without the hop to the asyncio loop
        msg = decode(sample.payload.to_bytes())  # type: ignore[attr-defined]
        check_envelope(msg, key=keys.data_key(RUN, "f1", "f2"), run=RUN, me="f2", neighbours=core.senders)
        hopless_pub.put(encode(trusted_message(RUN, "f2", "f1", msg.seq, msg.stamp, msg.fields)))

    hopless_sub = session.declare_subscriber("bench/hopless/ping", hopless)

    def on_message(key: str, payload: bytes) -> None:
        nonlocal seq
        msg = decode(payload)
        check_envelope(msg, key=key, run=RUN, me="f2", neighbours=core.senders)
        core.on_message(msg, msg.stamp)
        transport.publish(back, encode(trusted_message(RUN, "f2", "f1", seq, msg.stamp, msg.fields)))
        seq += 1

    transport.subscribe(keys.inbox_key(RUN, "f2"), on_message)
    stop = asyncio.Event()
    transport.subscribe("bench/stop", lambda k, p: stop.set())
    try:
        await stop.wait()
    finally:
        raw_sub.undeclare()
        hopless_sub.undeclare()
        transport.close()


async def ping(endpoint: str, samples: int, blocks: int) -> dict[str, list[int]]:
    loop = asyncio.get_running_loop()
    transport = ZenohTransport.open(ZenohOptions(connect=[endpoint]), loop)
    session = transport._res.session
    got = threading.Event()
    raw_sub = session.declare_subscriber("bench/raw/pong", lambda s: got.set())
    raw_pub = session.declare_publisher("bench/raw/ping")
    hop_got = threading.Event()

    def hopless_answer(sample: object) -> None:
        decode(sample.payload.to_bytes())  # type: ignore[attr-defined]
        hop_got.set()

    hopless_sub = session.declare_subscriber("bench/hopless/pong", hopless_answer)
    hopless_pub = session.declare_publisher("bench/hopless/ping")
    core = cores_for(scenarios.load("paper-first-order"), RUN)["f1"]
    waiting: list[asyncio.Future[int]] = []

    def on_answer(key: str, payload: bytes) -> None:  # the same receive path as an agent's inbox
        msg = decode(payload)
        check_envelope(msg, key=key, run=RUN, me="f1", neighbours=core.senders)
        core.on_message(msg, msg.stamp)
        if waiting and not waiting[-1].done():
            waiting[-1].set_result(time.perf_counter_ns())

    transport.subscribe(keys.inbox_key(RUN, "f1"), on_answer)
    fields = {"u0_hat": np.array([0.1]), "x0_hat": np.array([0.2])}
    key = keys.data_key(RUN, "f1", "f2")
    out: dict[str, list[int]] = {"raw": [], "framework": [], "hopless": []}
    try:
        await asyncio.sleep(1.0)  # let the subscriptions propagate
        seq = 0
        for block in range(blocks + 1):  # block 0 is warm-up
            raw, fw, hl = [], [], []
            for _ in range(samples // blocks):
                got.clear()
                t = time.perf_counter_ns()
                raw_pub.put(b"x" * 60)
                if not got.wait(2.0):  # blocking on purpose: the raw path has no event loop in it
                    continue
                raw.append(time.perf_counter_ns() - t)
            for _ in range(samples // blocks):
                hop_got.clear()
                t = time.perf_counter_ns()
                hopless_pub.put(encode(trusted_message(RUN, "f1", "f2", seq, 0.0, fields)))
                if not hop_got.wait(2.0):
                    continue
                hl.append(time.perf_counter_ns() - t)
            for _ in range(samples // blocks):
                fut = loop.create_future()
                waiting[:] = [fut]
                timer = loop.call_later(2.0, lambda fut=fut: fut.done() or fut.set_result(0))
                t = time.perf_counter_ns()
                transport.publish(key, encode(trusted_message(RUN, "f1", "f2", seq, float(seq), fields)))
                seq += 1
                done = await fut
                timer.cancel()
                if done:
                    fw.append(done - t)
            if block:
                out["raw"] += raw
                out["framework"] += fw
                out["hopless"] += hl
        transport.publish("bench/stop", b"")
        await asyncio.sleep(0.2)
    finally:
        raw_sub.undeclare()
        hopless_sub.undeclare()
        transport.close()
    return out


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--samples", type=int, default=2000)
    p.add_argument("--blocks", type=int, default=4)
    p.add_argument("--json")
    p.add_argument("--role", default="ping", choices=("ping", "pong"))
    p.add_argument("--endpoint")
    return p.parse_args()


if __name__ == "__main__":
    main()
