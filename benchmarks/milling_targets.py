"""Issue 12's HEB Milling targets: MRE <= 0.5 m, |mu| <= 0.2 m, sigma <= 0.2 m (Eqs. 20-22, from
the first reach of the path, docs/metrics.md), ``paper`` profile, this code's defaults.

Cells: circles 10/20/30/60 m x 1/3/10 agents with the differenced range rate, and Doppler and
fused with 30 agents; each cell over ``--seeds`` seeds, lockstep order. A cell meets the targets
when every seed does and every agent reached its path.

Usage: ``python benchmarks/milling_targets.py [--seeds 3] [--duration 300]
[--duration-30 600] [--jobs 2] [--doppler-small]``; prints the markdown table of docs/robustness.md.
"""

from __future__ import annotations

import argparse
import statistics
from concurrent.futures import ProcessPoolExecutor
from typing import Any

CIRCLES = (10, 20, 30, 60)
TARGETS = (0.5, 0.2, 0.2)


def run_one(job: tuple[int, int, str, int, float]) -> dict[str, Any]:
    from common.config import load
    from hsurf.simulation import run_scenario

    radius, agents, source, seed, duration = job
    over: dict[str, Any] = {"behaviour": "heb-milling", "shape": f"circle:{radius}",
                            "agents": agents, "seed": seed, "duration_s": duration,
                            "output.figure": False}
    if source != "differenced":
        over.update({"channel.doppler": True, "range_rate": source})
    run = run_scenario(load(None, over), order="lockstep").metrics["run"]
    return {"radius": radius, "agents": agents, "source": source, "seed": seed,
            "duration": duration, **{k: run[k] for k in ("mre_m", "mu_m", "sigma_m",
                                                         "agents_reached")}}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--duration-30", type=float, default=600.0,
                    help="30-agent cells (the start alone takes about 100 s there)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--doppler-small", action="store_true",
                    help="also Doppler and fused with 1, 3 and 10 agents ('up to 30 agents')")
    a = ap.parse_args()
    jobs = [(r, n, "differenced", s, a.duration) for r in CIRCLES for n in (1, 3, 10)
            for s in range(1, a.seeds + 1)]
    if a.doppler_small:
        jobs += [(r, n, src, s, a.duration) for src in ("doppler", "fused") for r in CIRCLES
                 for n in (1, 3, 10) for s in range(1, a.seeds + 1)]
    jobs += [(r, 30, src, s, a.duration_30) for src in ("doppler", "fused") for r in CIRCLES
             for s in range(1, a.seeds + 1)]
    with ProcessPoolExecutor(a.jobs) as ex:
        rows = list(ex.map(run_one, jobs))
    cells: dict[tuple[str, int, int], list[dict[str, Any]]] = {}
    for r in rows:
        cells.setdefault((r["source"], r["radius"], r["agents"]), []).append(r)
    print("| range rate | circle (m) | agents | run (s) | seeds | MRE median (max) (m) | "
          "mu median (worst) (m) | sigma median (max) (m) | agents reached | targets |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    mre_t, mu_t, sg_t = TARGETS
    for (src, radius, n), rs in cells.items():
        mre = [r["mre_m"] for r in rs]
        mu = [r["mu_m"] for r in rs]
        sg = [r["sigma_m"] for r in rs]
        reached = sum(r["agents_reached"] for r in rs)
        ok = sum(r["mre_m"] <= mre_t and abs(r["mu_m"]) <= mu_t and r["sigma_m"] <= sg_t
                 and r["agents_reached"] == n for r in rs)
        worst_mu = max(mu, key=abs)
        print(f"| {src} | {radius} | {n} | {rs[0]['duration']:.0f} | {len(rs)} | "
              f"{statistics.median(mre):.3f} ({max(mre):.3f}) | "
              f"{statistics.median(mu):+.3f} ({worst_mu:+.3f}) | "
              f"{statistics.median(sg):.3f} ({max(sg):.3f}) | {reached}/{n * len(rs)} | "
              f"{ok}/{len(rs)} seeds |", flush=True)


if __name__ == "__main__":
    main()
