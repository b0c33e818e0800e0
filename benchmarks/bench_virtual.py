"""Wall time of a 1000 s HEB Fencing run under virtual time, for 1, 3, 10, 30 and 100 agents.

Everything in one process on the in-process bus (``hsurf run`` without the figure). Each size is
run ``--repeats`` times, interleaved, and the median is reported with the speed-up over real time.
Usage: ``python benchmarks/bench_virtual.py [--sizes 1,3,10,30,100] [--repeats 3]``
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

from common.config import load
from hsurf.simulation import run_scenario


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="1,3,10,30,100")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--duration", type=float, default=1000.0)
    a = ap.parse_args()
    sizes = [int(s) for s in a.sizes.split(",")]
    times: dict[int, list[float]] = {n: [] for n in sizes}
    cpu: dict[int, list[float]] = {n: [] for n in sizes}
    for _ in range(a.repeats):
        for n in sizes:  # interleaved, so machine noise spreads over every size
            cfg = load(None, {"agents": n, "duration_s": a.duration, "output.figure": False})
            t0, c0 = time.perf_counter(), time.process_time()
            res = run_scenario(cfg)
            times[n].append(time.perf_counter() - t0)
            cpu[n].append(time.process_time() - c0)
            assert res.metrics["counters"]["ranges"] > 0
    print(f"# {platform.processor() or platform.machine()}, Python {platform.python_version()}, "
          f"{a.repeats} repeats, median")
    print("| agents | wall time (s), median | min-max | CPU time (s), median "
          "| x real time (wall) |")
    print("|---|---|---|---|---|")
    for n in sizes:
        med = statistics.median(times[n])
        print(f"| {n} | {med:.2f} | {min(times[n]):.2f}-{max(times[n]):.2f} | "
              f"{statistics.median(cpu[n]):.2f} | {a.duration / med:.0f}x |")
    print(json.dumps({str(n): times[n] for n in sizes}))


if __name__ == "__main__":
    main()
