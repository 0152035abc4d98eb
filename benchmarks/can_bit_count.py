"""The bus server's per-frame bit count (``transport.can_bus_timing.can_frame_bit_count``, byte
tables) against the bit-by-bit form it replaced, on the same random frames in the same run.

    python benchmarks/can_bit_count.py [--frames 4000] [--repeat 5]

Prints microseconds per frame for each and their ratio, after checking that both count the same.
"""
from __future__ import annotations

import argparse
import random
import sys
import time

from transport.can_bus_timing import can_frame_bit_count, crc15_can


def bitwise_bit_count(can_id: int, data: bytes, extended: bool) -> int:
    """The bit-by-bit count (the rig's form before the tables): bit list, CRC, stuffing, tail, IFS."""
    field = lambda v, w: [(v >> (w - 1 - i)) & 1 for i in range(w)]
    if extended:
        bits = [0] + field(can_id >> 18, 11) + [1, 1] + field(can_id & 0x3FFFF, 18) + [0, 0, 0]
    else:
        bits = [0] + field(can_id, 11) + [0, 0, 0]
    bits += field(len(data), 4) + [b for byte in data for b in field(byte, 8)]
    bits += field(crc15_can(bits), 15)
    stuff, run_bit, run_len = 0, -1, 0
    for bit in bits:
        run_bit, run_len = (bit, run_len + 1) if bit == run_bit else (bit, 1)
        if run_len == 5:
            stuff, run_bit, run_len = stuff + 1, 1 - bit, 1
    return len(bits) + stuff + 10 + 3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=4000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    rnd = random.Random(1)
    frames = [(rnd.randrange(0x800), rnd.randbytes(8), False) for _ in range(args.frames // 2)]
    frames += [(rnd.randrange(0x20000000), rnd.randbytes(rnd.randrange(9)), True) for _ in range(args.frames // 2)]
    wrong = [f for f in frames if bitwise_bit_count(*f) != can_frame_bit_count(*f)]
    if wrong:
        print(f"the two counts differ on {len(wrong)} frames, e.g. {wrong[0]}")
        return 1
    us = {}
    for name, fn in (("bit by bit", bitwise_bit_count), ("byte tables", can_frame_bit_count)):
        best = float("inf")
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            for f in frames:
                fn(*f)
            best = min(best, time.perf_counter() - t0)
        us[name] = best / len(frames) * 1e6
        print(f"{name:>12}: {us[name]:6.2f} us per frame (best of {args.repeat} over {len(frames)} frames)")
    print(f"ratio: the tables take {us['byte tables'] / us['bit by bit']:.2f} of the bit-by-bit time "
          f"({us['bit by bit'] / us['byte tables']:.1f}x faster); both agree on all {len(frames)} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
