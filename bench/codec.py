"""Encode + decode cost of one estimate message, next to bare msgpack on the same data (same process).

    python bench/codec.py [--number 200000]

Baseline: ``msgpack.packb`` + ``unpackb`` of the same map with the vectors as float lists and no
validation at all, i.e. the floor any msgpack wire format pays in CPython.
"""

from __future__ import annotations

import argparse
import timeit

import msgpack
import numpy as np

from lftrack.transport.wire import Message, check_envelope, decode, encode


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--number", type=int, default=200_000)
    args = p.parse_args()
    rows = []
    shapes = ((1, ("x0_hat", "u0_hat")), (1, ("x0_hat", "u0_hat", "v0_hat")), (3, ("x0_hat", "u0_hat", "v0_hat")))
    for dim, names in shapes:
        msg = Message("run1", "f1", "f2", 12345, 1.234, {n: np.arange(dim, dtype=float) + 0.5 for n in names})
        payload = encode(msg)
        plain = {"v": 1, "r": "run1", "s": "f1", "d": "f2", "n": 12345, "t": 1.234,
                 "f": {n: [0.5 + k for k in range(dim)] for n in names}}
        key = "lftrack/run1/f1/f2"
        cases = {
            "encode": lambda msg=msg: encode(msg),
            "decode": lambda payload=payload: decode(payload),
            "encode+decode": lambda msg=msg: decode(encode(msg)),
            "encode+decode+check_envelope": lambda msg=msg, key=key: check_envelope(
                decode(encode(msg)), key=key, run="run1", me="f2", neighbours=("f1", "f3")),
            "bare msgpack pack+unpack (baseline)": lambda plain=plain: msgpack.unpackb(msgpack.packb(plain)),
        }
        for name, fn in cases.items():
            best = min(timeit.repeat(fn, number=args.number // 10, repeat=7)) / (args.number // 10)
            rows.append((dim, len(names), len(payload), name, best * 1e6))
    base = {(d, f): us for d, f, _, n, us in rows if n.startswith("bare")}
    print("| dim | fields | bytes | operation | µs / message | × bare msgpack |\n|---|---|---|---|---|---|")
    for dim, nf, size, name, us in rows:
        print(f"| {dim} | {nf} | {size} | {name} | {us:.2f} | {us / base[(dim, nf)]:.2f} |")


if __name__ == "__main__":
    main()
