"""CPU per zenoh ``put`` with and without ``express``, alternated in one process (why estimates are not express).

    python bench/zenoh_put.py [--puts 9000] [--blocks 4]

A subscriber in a second process (peer, loopback TCP) receives every sample; this process publishes 90-byte samples
on three keys (an agent's three neighbours), 1 000 passes of 3 puts per second (paced: 3 puts, then a wait), with
the estimates' QoS (DROP, DATA_HIGH), ``express`` on and off in alternate blocks. Prints the CPU time of this
process (every thread, zenoh's included) per put, and the samples the subscriber counted.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import textwrap
import time

import zenoh

from lftrack.transport.zenoh_link import free_tcp_endpoint

PASSES_HZ = 1000.0  # passes of 3 puts per second: 3 000 puts per second

_SUBSCRIBER = textwrap.dedent("""
    import sys, time, zenoh
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", '["%s"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    n = [0]
    sub = session.declare_subscriber("bench/**", zenoh.handlers.Callback(lambda s: n.__setitem__(0, n[0] + 1),
                                                                         indirect=False))
    print("ready", flush=True)
    sys.stdin.readline()
    print(n[0], flush=True)
    session.close()
""")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--puts", type=int, default=9000, help="puts per block (default 9000)")
    ap.add_argument("--blocks", type=int, default=4, help="blocks, express on and off alternately (default 4)")
    args = ap.parse_args(argv)
    endpoint = free_tcp_endpoint()
    sub = subprocess.Popen([sys.executable, "-c", _SUBSCRIBER % endpoint], stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE, text=True)
    try:
        assert sub.stdout is not None and sub.stdin is not None
        if sub.stdout.readline().strip() != "ready":
            raise SystemExit("the subscriber did not start")
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        session = zenoh.open(conf)
        time.sleep(1.0)
        payload = bytes(90)
        print("| block | express | CPU µs per put |\n|---|---|---|")
        sent = 0
        for block in range(args.blocks):
            express = block % 2 == 0
            pubs = [session.declare_publisher(f"bench/{block}/{j}", express=express,
                                              congestion_control=zenoh.CongestionControl.DROP,
                                              priority=zenoh.Priority.DATA_HIGH) for j in range(3)]
            time.sleep(0.3)
            cpu, start = time.process_time(), time.perf_counter()
            for k in range(args.puts // 3):
                for pub in pubs:
                    pub.put(payload)
                pause = start + (k + 1) / PASSES_HZ - time.perf_counter()  # an agent's tick: 3 puts, then a wait
                if pause > 0:
                    time.sleep(pause)
            cpu = time.process_time() - cpu
            sent += 3 * (args.puts // 3)
            print(f"| {block + 1} | {express} | {1e6 * cpu / (3 * (args.puts // 3)):.1f} |", flush=True)
            for pub in pubs:
                pub.undeclare()
        time.sleep(0.5)
        session.close()
        sub.stdin.write("\n")
        sub.stdin.flush()
        print(f"subscriber received {sub.stdout.readline().strip()} of {sent}")
    finally:
        sub.kill()
        sub.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
