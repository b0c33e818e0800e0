"""Failsafes on a lossless channel, large swarms: the learned timeout against a fixed one.

127 agents (HEB Fencing, circle 30 m, ``paper`` profile with Doppler on as in
benchmarks/scaling.py, differenced range rate, 250 s: the first cycle is 135 s): the default
failsafe (``max(30 s, 4 learned cycles)``) against the fixed 30 s timeout of before
(``failsafe_cycles = 0``). 30 and 60 agents are in the tests
(tests/integration/test_failsafe.py).
Usage: ``python benchmarks/failsafe_scaling.py [--out docs/figures/scaling]``
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

CASES = ((127, "differenced", 250.0),)  # the largest swarm, past its first whole cycle (135 s)
VARIANTS = {"learned (default)": {}, "fixed 30 s (before)": {"controller.failsafe_cycles": 0.0}}


def run_one(job: tuple[int, str, float, str]) -> dict[str, Any]:
    from common.config import load
    from hsurf.simulation import run_scenario

    n, source, duration, variant = job
    over = {"agents": n, "range_rate": source, "duration_s": duration, "seed": 1,
            "channel.doppler": True, "output.figure": False, **VARIANTS[variant]}
    t0 = time.perf_counter()
    met = run_scenario(load(None, over)).metrics
    c = met["counters"]
    return {"agents": n, "source": source, "duration_s": duration, "variant": variant,
            "run": {k: met["run"][k] for k in ("mre_m", "mpe_m", "art_s", "dips")},
            "failsafe_entries": sum(e["no_range"]
                                    for e in c["failsafe_entries_per_agent"].values()),
            "failsafe_time_s": sum(c["failsafe_time_s_per_agent"].values()),
            "timeout_s": max(t or 0 for t in c["failsafe_timeout_s_per_agent"].values()),
            "wall_s": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="docs/figures/scaling")
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args()
    jobs = [(n, s, d, v) for n, s, d in CASES for v in VARIANTS]
    with ProcessPoolExecutor(max_workers=a.jobs) as ex:
        rows = list(ex.map(run_one, jobs))
    Path(a.out).mkdir(parents=True, exist_ok=True)
    (Path(a.out) / "failsafe_scaling.json").write_text(json.dumps(rows, indent=1) + "\n")
    print("| agents | range rate | s | failsafe | MRE (m) | MPE (m) | ART (s) | failsafe "
          "entries | time in failsafe (agent s) | timeout (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        m = r["run"]
        print(f"| {r['agents']} | {r['source']} | {r['duration_s']:.0f} | {r['variant']} | "
              f"{m['mre_m']:.3g} | {m['mpe_m']:.3g} | {m['art_s']:.3g} | "
              f"{r['failsafe_entries']} | {r['failsafe_time_s']:.0f} | {r['timeout_s']:.0f} |")


if __name__ == "__main__":
    main()
