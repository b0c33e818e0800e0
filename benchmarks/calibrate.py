"""Calibrate the paper's unknowns on the 1-agent HEB Fencing row of Table 6 (and only on it).

Grid over the in-boundary behaviour of the simulation and the heading slew rate, several seeds
each; prints the median MRE, MPE and ART of each cell next to the paper's 1.458 / 0.698 / 8.437,
and the cell with the smallest summed relative error. Usage:

    python benchmarks/calibrate.py [--seeds 5] [--duration 1000] [--jobs 2]
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
from concurrent.futures import ProcessPoolExecutor

PAPER = {"mre_m": 1.458, "mpe_m": 0.698, "art_s": 8.437}


def one(args: tuple[str, float, float, int, float]) -> dict:
    from common.config import load
    from hsurf.simulation import run_scenario

    inside, period, rate, seed, duration = args
    cfg = load(None, {"agents": 1, "seed": seed, "duration_s": duration,
                      "controller.inside": inside, "controller.inside_period_s": period,
                      "vehicle.heading_rate_deg_s": rate, "output.figure": False})
    return run_scenario(cfg).metrics["run"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--duration", type=float, default=1000.0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--rates", default="15,20,30,45,60")
    ap.add_argument("--insides", default="keep-heading:0,random-turns:10,random-turns:30,"
                                         "random-turns:60")
    a = ap.parse_args()
    rates = [float(r) for r in a.rates.split(",")]
    insides = [(s.split(":")[0], float(s.split(":")[1])) for s in a.insides.split(",")]
    cells = list(itertools.product(insides, rates))
    jobs = [(i, max(p, 1.0), r, s, a.duration)
            for (i, p), r in cells for s in range(1, a.seeds + 1)]
    with ProcessPoolExecutor(a.jobs) as ex:
        res = list(ex.map(one, jobs))
    rows = []
    for k, ((inside, period), rate) in enumerate(cells):
        rs = res[k * a.seeds:(k + 1) * a.seeds]
        med = {m: statistics.median(r[m] for r in rs) for m in PAPER}
        err = sum(abs(med[m] - PAPER[m]) / PAPER[m] for m in PAPER)
        rows.append({"inside": inside, "period_s": period, "rate_deg_s": rate, **med,
                     "dips": statistics.median(r["dips"] for r in rs), "rel_err_sum": err})
    for r in sorted(rows, key=lambda r: r["rel_err_sum"]):
        print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in r.items()}))


if __name__ == "__main__":
    main()
