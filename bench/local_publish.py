"""CPU per estimate between two agents of one host: handed over in the session vs through a zenoh ``put``.

    python bench/local_publish.py [--agents 50] [--passes 200] [--blocks 3]

One session shared by ``--agents`` transports, as in an agent host, each subscribed to its inbox, and a second
session (loopback TCP) subscribed to an inbox of its own, so that the wire is up. Each pass, every agent publishes
one 120-byte estimate to its next neighbour, then the loop sleeps 2 ms. Blocks alternate ``publish`` (estimates:
handed to the session's own subscriptions, no put while nobody elsewhere matches the key) with
``reliable_publish`` on the same keys (through zenoh's put and its local delivery: what every estimate cost
before). Prints the process's CPU time per message, publish and delivery to the handler included.
"""

from __future__ import annotations

import argparse
import asyncio
import time

from lftrack.transport.keys import data_key, inbox_key
from lftrack.transport.zenoh_link import ZenohOptions, ZenohTransport, free_tcp_endpoint


async def _main(agents: int, passes: int, blocks: int) -> None:
    loop = asyncio.get_running_loop()
    endpoint = free_tcp_endpoint()
    host = ZenohTransport.open(ZenohOptions(listen=[endpoint]), loop)
    other = ZenohTransport.open(ZenohOptions(listen=[free_tcp_endpoint()], connect=[endpoint]), loop)
    shares = [host.share() for _ in range(agents)]
    delivered = [0]

    def count(key: str, payload: bytes) -> None:
        delivered[0] += 1

    try:
        for k, t in enumerate(shares):
            t.subscribe(inbox_key("b", f"f{k + 1}"), count)
        other.subscribe(inbox_key("b", f"f{agents + 1}"), count)
        await asyncio.sleep(1.0)
        keys = [data_key("b", f"f{k + 1}", f"f{(k + 1) % agents + 1}") for k in range(agents)]
        payload = bytes(120)
        for block in range(2 * blocks):
            how = "publish" if block % 2 == 0 else "reliable_publish"
            sends = [getattr(t, how) for t in shares]
            before, cpu = delivered[0], time.process_time()
            for _ in range(passes):
                for send, key in zip(sends, keys, strict=True):
                    send(key, payload)
                await asyncio.sleep(0.002)
            await asyncio.sleep(0.05)  # the last deliveries
            cpu = time.process_time() - cpu
            n = passes * agents
            print(f"{how:16s}: {1e6 * cpu / n:5.1f} µs of CPU per message, {delivered[0] - before} of {n} delivered",
                  flush=True)
    finally:
        for t in (*shares, other, host):
            t.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", type=int, default=50)
    p.add_argument("--passes", type=int, default=200)
    p.add_argument("--blocks", type=int, default=3)
    args = p.parse_args()
    asyncio.run(_main(args.agents, args.passes, args.blocks))


if __name__ == "__main__":
    main()
