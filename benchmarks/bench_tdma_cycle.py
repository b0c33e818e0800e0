"""The Floater's TDMA cycle against its physical minimum, and the cost of a growing swarm.

For each swarm size and channel profile, one HEB Fencing run (every service in one process under
virtual time, ``hsurf run`` without the figure) and:

* the measured mean cycle: simulated time of the completed cycles / their number (a cycle pings
  every active agent once, plus any inactive ones being probed);
* its physical minimum, per agent ``2 ping airtime + turnaround + 2 r / c + broadcast airtime +
  guard`` with ``r`` that agent's mean true range over the run, summed over the agents;
* with loss (``field``) a lost ping ends its slot early (no broadcast follows), so the cycle can
  be shorter than that minimum; what loss costs shows in the time per successful range against
  the per-agent minimum (``slot ratio``);
* the cost: wall time per simulated second and bus messages per simulated second.

Runs are sequential (one at a time) so that the wall times are not disturbed by each other.
Usage: ``python benchmarks/bench_tdma_cycle.py [--sizes 1,2,3,5,10,20,30,40,50]
[--profiles paper,pool,field] [--duration 300] [--out docs/figures/scaling]``
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from acoustic_channel_emulator.channel import get_profile
from common.config import load
from common.keys import FLOATER, agent_node
from hsurf.simulation import run_scenario


def one(n: int, profile: str, duration: float, range_rate: str = "differenced") -> dict[str, Any]:
    over: dict[str, Any] = {"agents": n, "duration_s": duration, "profile": profile,
                            "output.figure": False, "range_rate": range_rate}
    if range_rate != "differenced" and profile == "paper":
        over["channel.doppler"] = True
    cfg = load(None, over)
    t0 = time.perf_counter()
    res = run_scenario(cfg)
    wall = time.perf_counter() - t0
    sw = res.swarm
    sched = sw.floater.scheduler
    measured = sched.cycle_start / (sched.cycle - 1) if sched.cycle > 1 else float("nan")
    p = get_profile(cfg.profile, **cfg.channel)
    guard = p.guard_s if cfg.scheduler.guard_s is None else cfg.scheduler.guard_s
    fl = sw.recorder.arrays(FLOATER)
    minimum = 0.0
    for i in range(1, n + 1):
        a = sw.recorder.arrays(agent_node(i))
        k = min(len(a["t"]), len(fl["t"]))
        r = float(np.mean(np.hypot(a["x"][:k] - fl["x"][:k], a["y"][:k] - fl["y"][:k])))
        minimum += (2 * p.ping_airtime_s + p.turnaround_s + 2 * r / p.sound_speed_mps
                    + p.data_airtime(64) + guard)
    c = res.metrics["counters"]
    return {"agents": n, "profile": profile, "range_rate": range_rate,
            "cycle_measured_s": measured, "cycle_minimum_s": minimum,
            "ratio": measured / minimum, "cycles": sched.cycle - 1,
            "slot_ratio": (duration / max(1, c["ranges"])) / (minimum / n),
            "timeouts": c["ping_timeouts"], "wall_s": wall,
            "wall_per_sim_s_ms": 1000 * wall / duration,
            "bus_msgs_per_sim_s": c["bus_messages"] / duration,
            "own_update_hz": float(np.mean(list(c["range_updates_per_agent"].values())))
            / duration,
            "heb_update_hz": float(np.mean(list(
                (c["doppler_updates_per_agent"] if range_rate != "differenced"
                 else c["range_updates_per_agent"]).values()))) / duration}


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for prof in sorted({r["profile"] for r in rows if r["range_rate"] == "differenced"}):
        rs = [r for r in rows if r["profile"] == prof and r["range_rate"] == "differenced"]
        n = [r["agents"] for r in rs]
        (ln,) = ax.plot(n, [r["cycle_measured_s"] for r in rs], "o-", label=f"{prof}: measured")
        ax.plot(n, [r["cycle_minimum_s"] for r in rs], "--", color=ln.get_color(),
                label=f"{prof}: physical minimum")
        ax2.plot(n, [r["ratio"] for r in rs], "o-", color=ln.get_color(), label=prof)
    ax.set_xlabel("agents")
    ax.set_ylabel("TDMA cycle (s)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax2.set_xlabel("agents")
    ax2.set_ylabel("measured / physical minimum")
    ax2.axhline(1.0, color="k", lw=0.8)
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110, metadata={"Software": "hsurf"})
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="1,2,3,5,10,20,30,40,50")
    ap.add_argument("--profiles", default="paper,pool,field")
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--out", default="docs/figures/scaling")
    a = ap.parse_args()
    sizes = [int(s) for s in a.sizes.split(",")]
    rows = []
    for prof in a.profiles.split(","):
        for n in sizes:
            rows.append(one(n, prof, a.duration))
    for n in sizes:  # the cost of Doppler: every agent processes every broadcast
        rows.append(one(n, "paper", a.duration, "doppler"))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "tdma_cycle.json").write_text(json.dumps(rows, indent=1) + "\n")
    plot(rows, out / "tdma_cycle.png")
    print(f"# {platform.processor() or platform.machine()}, Python "
          f"{platform.python_version()}, {a.duration:g} simulated s per run, sequential")
    print("| profile | range rate | agents | cycle measured (s) | physical minimum (s) | ratio | "
          "slot ratio | timeouts | HEB update (Hz/agent) | wall (ms per sim s) | "
          "bus msgs per sim s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['profile']} | {r['range_rate']} | {r['agents']} | "
              f"{r['cycle_measured_s']:.3f} | {r['cycle_minimum_s']:.3f} | {r['ratio']:.3f} | "
              f"{r['slot_ratio']:.3f} | {r['timeouts']} | {r['heb_update_hz']:.3f} | "
              f"{r['wall_per_sim_s_ms']:.1f} | "
              f"{r['bus_msgs_per_sim_s']:.0f} |")


if __name__ == "__main__":
    main()
