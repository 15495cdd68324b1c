#!/usr/bin/env python
"""FRI fuzzing at scale: the properties of ``tests/test_fri_fuzz.py`` with many more cases.

    python bench/bench_fri_fuzz.py [--cases 100000] [--target gateway|fri_mock|both] [--seed-random]

Mutated monitoring datagrams into the gateway core and mutated command datagrams into fri-mock's core (bit
flips, truncation, duplicated and missing fields, wrong counts, wrong 2.7 frame length and CRC; FRI 1.15, 2.5
and 2.7). Exits 1 with the falsifying case when a property breaks: an exception, an invalid datagram accepted,
or a torque from a rejected one. Prints the cases run per target and their rate, beside an in-run reference:
the rate of plain ``wire.decode_monitoring`` calls on a valid datagram (what one case costs at least).
Random by default (each run explores new cases); ``--derandomize`` repeats the CI's sequence.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--cases", type=int, default=100_000, help="cases per target (default: %(default)s)")
    parser.add_argument("--target", choices=["gateway", "fri_mock", "both"], default="both")
    parser.add_argument("--derandomize", action="store_true", help="the fixed sequence the CI runs")
    args = parser.parse_args()

    from common.fri import wire
    from tests import fri_fuzz

    f = wire.features("2.7")
    valid = wire.encode_monitoring(fri_fuzz.monitoring_message(101, f), f)
    n_ref = 20_000
    start = time.perf_counter()
    for _ in range(n_ref):
        wire.decode_monitoring(valid, f=f)
    ref_rate = n_ref / (time.perf_counter() - start)
    print(f"reference: wire.decode_monitoring of a valid 2.7 datagram: {ref_rate:,.0f} /s")
    failed = False
    for target in (["gateway", "fri_mock"] if args.target == "both" else [args.target]):
        start = time.perf_counter()
        try:
            fri_fuzz.run(target, args.cases, derandomize=args.derandomize)
        except Exception as exc:  # noqa: BLE001 - report the falsifying case and go on with the next target
            print(f"{target}: FAILED after {time.perf_counter() - start:.1f} s: {type(exc).__name__}: {exc}")
            failed = True
            continue
        elapsed = time.perf_counter() - start
        rate = args.cases / elapsed
        print(f"{target}: {args.cases:,} cases passed in {elapsed:.1f} s ({rate:,.0f} /s, "
              f"{ref_rate / rate:.0f}x the cost of one plain decode)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
