#!/usr/bin/env python
"""Fuzzing benchmark: many more bus-input cases per target than CI runs, with a fresh seed each run.

    python bench/bench_fuzz.py [--cases 100000] [--targets controller/config,...] [--seed N] [--json OUT]

The same targets, payload generator and contract as ``tests/test_fuzz_bus.py`` (see ``tests/fuzz_inputs.py``):
every input is rejected with an event or applied (saturations as warnings), nothing raises out of a handler, the
loop keeps stepping with finite states and bounded torques, and the controller's effective config is the fold
of the accepted updates. Per target it prints the cases run, how they ended, the failures (must be 0) and the
rate, beside an in-run reference: the rate of generating the same payloads without sending them, so the ratio
is the cost of the stack's handlers and steps. Exit status 1 when any target failed.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from hypothesis import HealthCheck, Phase, given, seed, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from tests.fuzz_inputs import INPUTS, FuzzStack, Outcome, payloads  # noqa: E402

BATCH = 20


def run_target(rel: str, cases: int, run_seed: int) -> tuple[Outcome, float, float]:
    """Fuzz ``rel`` with ``cases`` inputs; returns the outcome, its wall time [s] and the generation-only time [s]."""
    examples = max(1, cases // BATCH)
    kw = dict(max_examples=examples, deadline=None, database=None, suppress_health_check=list(HealthCheck),
              phases=[Phase.generate, Phase.shrink])
    strategy = st.lists(st.tuples(payloads(INPUTS[rel]), st.booleans()), min_size=BATCH, max_size=BATCH)

    # Reference: drawing the same payloads, nothing sent (a tenth of the examples is enough for a rate).
    drawn = [0]

    @seed(run_seed)
    @settings(**{**kw, "max_examples": max(50, examples // 10)})
    @given(strategy)
    def generate_only(batch):
        drawn[0] += len(batch)

    t0 = time.perf_counter()
    generate_only()
    generate_s = (time.perf_counter() - t0) * examples * BATCH / max(drawn[0], 1)

    stack = FuzzStack()
    outcome = Outcome()

    @seed(run_seed)
    @settings(**kw)
    @given(strategy)
    def fuzz(batch):
        for payload, by_get in batch:
            stack.send(rel, payload, by_get, outcome)
        stack.step(outcome)
        assert not outcome.failures, "\n".join(outcome.failures[:5])

    t0 = time.perf_counter()
    try:
        fuzz()
        stack.check_config(outcome)
    except AssertionError:
        pass  # the failures are in the outcome (hypothesis has shrunk and printed the case)
    finally:
        stack.close()
    return outcome, time.perf_counter() - t0, generate_s


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=100_000, help="cases per target (default 100000)")
    parser.add_argument("--targets", default=",".join(INPUTS), help="comma-separated input keys (default: all)")
    parser.add_argument("--seed", type=int, default=None, help="hypothesis seed (default: a fresh one, printed)")
    parser.add_argument("--json", type=Path, help="also write the figures as JSON")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # the finally blocks stop the children it started
    run_seed = args.seed if args.seed is not None else int.from_bytes(os.urandom(4), "little")
    targets = [t.strip() for t in args.targets.split(",") if t.strip()]
    unknown = [t for t in targets if t not in INPUTS]
    if unknown:
        parser.error(f"unknown target {unknown[0]!r}: choose from {', '.join(INPUTS)}")
    print(f"bus fuzzing: {args.cases} cases per target, batches of {BATCH}, seed {run_seed}, "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(f"{'target':<22}{'cases':>8}{'rejected':>10}{'saturated':>10}{'accepted':>10}{'failures':>10}"
          f"{'cases/s':>10}{'gen only/s':>12}{'ratio':>7}")
    rows, failed = [], False
    for rel in targets:
        outcome, wall_s, generate_s = run_target(rel, args.cases, run_seed)
        rate, reference = outcome.cases / wall_s, outcome.cases / max(generate_s, 1e-9)
        failed |= bool(outcome.failures) or outcome.cases < args.cases
        print(f"{rel:<22}{outcome.cases:>8}{outcome.rejected:>10}{outcome.saturated:>10}{outcome.accepted:>10}"
              f"{len(outcome.failures):>10}{rate:>10.0f}{reference:>12.0f}{reference / rate:>7.2f}")
        for failure in outcome.failures[:3]:
            print(f"    {failure}")
        rows.append({"target": rel, "cases": outcome.cases, "rejected": outcome.rejected, "saturated": outcome.saturated,
                     "accepted": outcome.accepted, "failures": outcome.failures, "wall_s": wall_s,
                     "generate_only_s": generate_s})
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    if args.json:
        args.json.write_text(json.dumps({"seed": run_seed, "batch": BATCH, "targets": rows}, indent=2))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
