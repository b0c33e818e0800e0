"""``hsurf run --order asyncio`` (asyncio's order of one instant, the order of the results before
lockstep became the default) against ``hsurf run`` (lockstep, the order of ``hsurf sim``, which
writes the same bytes: tests/integration/test_lockstep.py), per seed.

For each behaviour and seed: both orders in one process, the relative difference of each metric,
and beside it the spread of the same metric across the seeds (what a different draw moves). Prints
a markdown table.

    python benchmarks/bench_order.py --behaviours heb-milling,heb-fencing --seeds 1,2,3
"""

from __future__ import annotations

import argparse
import statistics

from common.config import load
from hsurf.simulation import run_scenario

KEYS = {"milling": ("mre_m", "sigma_m", "mu_m"), "fencing": ("mre_m", "mpe_m", "art_s")}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--behaviours", default="heb-milling,heb-fencing")
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--agents", type=int, default=3)
    ap.add_argument("--duration", type=float, default=1000.0)
    a = ap.parse_args()
    seeds = [int(s) for s in a.seeds.split(",")]
    print(f"{a.agents} agents x {a.duration:g} s; metrics asyncio / lockstep order; diff = "
          "(lockstep - asyncio) / |asyncio|\n")
    print("| behaviour | seed | " + " | ".join(f"metric {i + 1}: asyncio / lockstep (diff)"
                                               for i in range(3)) + " | max diff |")
    print("|---|---|---|---|---|---|")
    for beh in a.behaviours.split(","):
        keys = KEYS["milling" if beh.endswith("milling") else "fencing"]
        per: dict[str, list[float]] = {k: [] for k in keys}
        diffs: dict[str, list[float]] = {k: [] for k in keys}
        for seed in seeds:
            cfg = load(None, {"agents": a.agents, "behaviour": beh, "duration_s": a.duration,
                              "seed": seed, "output.figure": False})
            x = run_scenario(cfg, order="asyncio").metrics["run"]
            y = run_scenario(cfg).metrics["run"]
            cells, worst = [], 0.0
            for k in keys:
                d = (y[k] - x[k]) / abs(x[k]) if x[k] else 0.0
                per[k].append(x[k])
                diffs[k].append(d)
                worst = max(worst, abs(d))
                cells.append(f"{k} {x[k]:.4g} / {y[k]:.4g} ({100 * d:+.1f} %)")
            print(f"| {beh} | {seed} | " + " | ".join(cells) + f" | {100 * worst:.1f} % |",
                  flush=True)
        means = []
        for k in keys:
            mean_d = statistics.mean(diffs[k])
            spread = (statistics.pstdev(per[k]) / abs(statistics.mean(per[k]))
                      if statistics.mean(per[k]) else 0.0)
            means.append(f"{k}: mean diff {100 * mean_d:+.1f} %, seed spread (CV, asyncio) "
                         f"{100 * spread:.1f} %")
        print(f"| {beh} | all | " + " | ".join(means) + " | |", flush=True)


if __name__ == "__main__":
    main()
