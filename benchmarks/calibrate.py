"""Calibrate the paper's unknowns on the 1-agent HEB Fencing row of Table 6 (and only on it).

A sweep (hsurf/sweep, resumable, every core or a Dask cluster): the in-boundary behaviour of the
simulation (cases) times the heading slew rate (an axis), several seeds each; prints the median
MRE, MPE and ART of each cell next to the paper's 1.458 / 0.698 / 8.437, the cell with the
smallest summed relative error first. Usage:

    python benchmarks/calibrate.py [--seeds 5] [--duration 1000] [--jobs 2] [--cluster ADDR]
                                   [--out out/calibrate]
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from hsurf.sweep import DaskBackend, LocalBackend, SweepSpec, run_sweep
from hsurf.sweep.spec import Axis

PAPER = {"mre_m": 1.458, "mpe_m": 0.698, "art_s": 8.437}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--duration", type=float, default=1000.0)
    ap.add_argument("--jobs", type=int)
    ap.add_argument("--cluster", help="a Dask scheduler, e.g. tcp://10.0.0.5:8786")
    ap.add_argument("--out", default="out/calibrate")
    ap.add_argument("--rates", default="15,20,30,45,60")
    ap.add_argument("--insides", default="keep-heading:0,random-turns:10,random-turns:30,"
                                         "random-turns:60")
    a = ap.parse_args()
    rates = tuple(float(r) for r in a.rates.split(","))
    cases = tuple({"controller.inside": s.split(":")[0],
                   "controller.inside_period_s": max(float(s.split(":")[1]), 1.0)}
                  for s in a.insides.split(","))
    spec = SweepSpec(base={"agents": 1, "duration_s": a.duration}, cases=cases,
                     axes=(Axis("vehicle.heading_rate_deg_s", values=rates),),
                     seeds=tuple(range(1, a.seeds + 1)))
    backend = DaskBackend(a.cluster) if a.cluster else LocalBackend(a.jobs)
    res = run_sweep(spec, Path(a.out), backend=backend)
    cells: dict[str, list[dict]] = {}
    points: dict[str, dict] = {}
    for run in res.runs:
        key = json.dumps(run.point, sort_keys=True)
        points[key] = run.point
        cells.setdefault(key, []).append(res.metrics[run.run_id]["run"])
    rows = []
    for key, rs in cells.items():
        p = points[key]
        med = {m: statistics.median(r[m] for r in rs) for m in PAPER}
        err = sum(abs(med[m] - PAPER[m]) / PAPER[m] for m in PAPER)
        rows.append({"inside": p["controller.inside"],
                     "period_s": p["controller.inside_period_s"],
                     "rate_deg_s": p["vehicle.heading_rate_deg_s"], **med,
                     "dips": statistics.median(r["dips"] for r in rs), "rel_err_sum": err})
    for r in sorted(rows, key=lambda r: r["rel_err_sum"]):
        print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in r.items()}))


if __name__ == "__main__":
    main()
