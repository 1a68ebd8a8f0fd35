"""Benchmark: in-process steps/s of dsarsa-x (kmax 15), dsarsa-k and mbs-rmax on wmaze, delay 5, one core.

And of dsarsa-r (kmax 10, acks) on wmaze with the random delay 3-7, which runs interpreted
Python (no target).

Run: .venv/bin/python tests/bench/bench_inprocess.py [--steps N] [--repeats R]
Prints the process's first run (the compiled kernel's load included) and, after it, each
repeat and the median. Not a timed test: the targets (100,000, 400,000 and 200,000
steps/s) are checked by reading the figures, recorded in docs/performance.md.
"""

from __future__ import annotations

import argparse
import statistics
import time

from dsarsa.common.config import RunConfig
from dsarsa.deploy.compose import run_once


def measure(cfg: RunConfig) -> float:
    t0 = time.perf_counter()
    out = run_once(cfg, 0)
    return len(out.record.predicted_delay) / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30000)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    cases = {
        "dsarsa-x kmax=15": RunConfig(world="wmaze", algo="dsarsa-x", kmax=15, delay="5", steps=a.steps),
        "dsarsa-k k=5": RunConfig(world="wmaze", algo="dsarsa-k", k=5, delay="5", steps=a.steps),
        "mbs-rmax k=5": RunConfig(world="wmaze", algo="mbs-rmax", k=5, delay="5", steps=a.steps),
        "dsarsa-r kmax=10": RunConfig(world="wmaze", algo="dsarsa-r", kmax=10, ack=True, delay="3-7", steps=a.steps),
    }
    print(f"in-process, wmaze, delay 5 (dsarsa-r: 3-7), {a.steps} steps, {a.repeats} repeats (steps/s)")
    for name, cfg in cases.items():
        cfg = cfg.resolve()
        t0 = time.perf_counter()
        run_once(cfg, 0)
        print(f"  {name:18s} first run, load included: {time.perf_counter() - t0:.2f} s")
        rates = [measure(cfg) for _ in range(a.repeats)]
        print(f"  {name:18s} median {statistics.median(rates):9,.0f}   runs: {', '.join(f'{r:,.0f}' for r in rates)}")


if __name__ == "__main__":
    main()
