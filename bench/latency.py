"""Publish → neighbour's mailbox latency through lftrack's stack, next to raw Zenoh ping-pong, same run.

Two processes on loopback, explicit endpoints, no multicast. Both paths are measured as round trips
(one clock, no cross-process clock error) and reported as one-way = RTT / 2:

- raw:       ping ``put`` → pong's zenoh callback re-``put``s the bytes → ping's callback.
- framework: an agent's message is encoded, published through ``ZenohTransport`` (DROP, DATA_HIGH),
  delivered to the neighbour's asyncio loop, decoded, checked (``check_envelope``) and stored in a
  ``FollowerCore`` mailbox, which then answers the same way; the ping side decodes the answer.

- codec_in_callback: the framework's decode / check / encode done in the zenoh callback thread, without
  the hop to the asyncio loop (not how agents run: it only splits the framework's cost in two).

Blocks of the three paths alternate so machine noise hits them alike. ``--secure`` runs both sessions as in
``lftrack run --secure``: TLS endpoints, mutual TLS with a fresh CA (ping is f1, pong is f2), the run's access
control (every path then uses data keys of the run, which the ACL allows on the f1 <-> f2 link).

    python bench/latency.py [--samples 2000] [--blocks 4] [--json OUT] [--secure]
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
DATA = keys.data_run_id(RUN, 0.0)  # the framework path's run id ("bench-0")
# Keys of the other paths; with --secure they must be data keys of the run on the f1 <-> f2 link (the ACL).
RAW, HOPLESS, STOP = (keys.data_run_id(RUN, k / 1000) for k in (1, 2, 3))


def _options(secure: str | None, ident: str, **kw: Any) -> ZenohOptions:
    if secure is None:
        return ZenohOptions(**kw)
    from lftrack.agents.secure import secure_cfg, tls_endpoints

    kw = {k: tls_endpoints(v) for k, v in kw.items()}
    return ZenohOptions(**kw, cfg=["listen/endpoints:[]"] * ("listen" not in kw) + secure_cfg(Path(secure), ident,
                                                                                           run=RUN))


def main() -> None:
    args = parse_args()
    if args.role == "pong":
        asyncio.run(pong(args.endpoint, args.certs))
        return
    endpoint = free_tcp_endpoint()
    certs = None
    if args.secure:
        import tempfile

        from lftrack.agents.secure import write_certs

        certs = str(write_certs(scenarios.load("paper-first-order"), Path(tempfile.mkdtemp()) / "certs", run=RUN))
    pong_proc = subprocess.Popen([sys.executable, __file__, "--role", "pong", "--endpoint", endpoint,
                                  *(["--certs", certs] if certs else [])])
    try:
        result = asyncio.run(ping(endpoint, args.samples, args.blocks, certs))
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


async def pong(endpoint: str, certs: str | None = None) -> None:
    loop = asyncio.get_running_loop()
    transport = ZenohTransport.open(_options(certs, "f2", listen=[endpoint]), loop)
    core = cores_for(scenarios.load("paper-first-order"), DATA)["f2"]
    session = transport._res.session  # raw path: the same session, zenoh callbacks only
    raw_pub = session.declare_publisher(keys.data_key(RAW, "f2", "f1"))
    raw_sub = session.declare_subscriber(keys.data_key(RAW, "f1", "f2"), lambda s: raw_pub.put(s.payload.to_bytes()))
    back = keys.data_key(DATA, "f2", "f1")
    seq = 0
    hopless_pub = session.declare_publisher(keys.data_key(HOPLESS, "f2", "f1"))

    def hopless(sample: object) -> None:  # the framework's work without the hop to the asyncio loop
        msg = decode(sample.payload.to_bytes())  # type: ignore[attr-defined]
        check_envelope(msg, key=keys.data_key(DATA, "f1", "f2"), run=DATA, me="f2", neighbours=core.senders)
        hopless_pub.put(encode(trusted_message(DATA, "f2", "f1", msg.seq, msg.stamp, msg.fields)))

    hopless_sub = session.declare_subscriber(keys.data_key(HOPLESS, "f1", "f2"), hopless)

    def on_message(key: str, payload: bytes) -> None:
        nonlocal seq
        msg = decode(payload)
        check_envelope(msg, key=key, run=DATA, me="f2", neighbours=core.senders)
        core.on_message(msg, msg.stamp)
        transport.publish(back, encode(trusted_message(DATA, "f2", "f1", seq, msg.stamp, msg.fields)))
        seq += 1

    transport.subscribe(keys.inbox_key(DATA, "f2"), on_message)
    stop = asyncio.Event()
    transport.subscribe(keys.data_key(STOP, "f1", "f2"), lambda k, p: stop.set())
    try:
        await stop.wait()
    finally:
        raw_sub.undeclare()
        hopless_sub.undeclare()
        transport.close()


async def ping(endpoint: str, samples: int, blocks: int, certs: str | None = None) -> dict[str, list[int]]:
    loop = asyncio.get_running_loop()
    transport = ZenohTransport.open(_options(certs, "f1", connect=[endpoint]), loop)
    session = transport._res.session
    got = threading.Event()
    raw_sub = session.declare_subscriber(keys.data_key(RAW, "f2", "f1"), lambda s: got.set())
    raw_pub = session.declare_publisher(keys.data_key(RAW, "f1", "f2"))
    hop_got = threading.Event()

    def hopless_answer(sample: object) -> None:
        decode(sample.payload.to_bytes())  # type: ignore[attr-defined]
        hop_got.set()

    hopless_sub = session.declare_subscriber(keys.data_key(HOPLESS, "f2", "f1"), hopless_answer)
    hopless_pub = session.declare_publisher(keys.data_key(HOPLESS, "f1", "f2"))
    core = cores_for(scenarios.load("paper-first-order"), DATA)["f1"]
    waiting: list[asyncio.Future[int]] = []

    def on_answer(key: str, payload: bytes) -> None:  # the same receive path as an agent's inbox
        msg = decode(payload)
        check_envelope(msg, key=key, run=DATA, me="f1", neighbours=core.senders)
        core.on_message(msg, msg.stamp)
        if waiting and not waiting[-1].done():
            waiting[-1].set_result(time.perf_counter_ns())

    transport.subscribe(keys.inbox_key(DATA, "f1"), on_answer)
    fields = {"u0_hat": np.array([0.1]), "x0_hat": np.array([0.2])}
    key = keys.data_key(DATA, "f1", "f2")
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
                hopless_pub.put(encode(trusted_message(DATA, "f1", "f2", seq, 0.0, fields)))
                if not hop_got.wait(2.0):
                    continue
                hl.append(time.perf_counter_ns() - t)
            for _ in range(samples // blocks):
                fut = loop.create_future()
                waiting[:] = [fut]
                timer = loop.call_later(2.0, lambda fut=fut: fut.done() or fut.set_result(0))
                t = time.perf_counter_ns()
                transport.publish(key, encode(trusted_message(DATA, "f1", "f2", seq, float(seq), fields)))
                seq += 1
                done = await fut
                timer.cancel()
                if done:
                    fw.append(done - t)
            if block:
                out["raw"] += raw
                out["framework"] += fw
                out["hopless"] += hl
        transport.publish(keys.data_key(STOP, "f1", "f2"), b"")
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
    p.add_argument("--secure", action="store_true", help="mutual TLS and the run's access control on both sessions")
    p.add_argument("--certs", help=argparse.SUPPRESS)  # pong's certificate folder
    return p.parse_args()


if __name__ == "__main__":
    main()
