"""``hsurf sim`` against ``hsurf run``: the same scenario and seed, lockstep or scaled clocks.

For each swarm size and clock (``lockstep``, or a time scale), runs the distributed simulation
(every service its own process over Zenoh) and the one-process virtual-time run of the same
scenario side by side, ``--repeats`` times each, and reports median wall times (the lockstep run
including start-up, and the start-up alone: every process up and joined), their ratio, whether
the distributed trajectory is byte-identical to ``hsurf run`` (its default, lockstep order), the
metrics of ``hsurf run`` and ``hsurf sim`` side by side, the number of range updates each
agent got (a time scale the machine cannot hold shows up first as fewer updates: the TDMA slots
stretch), and the CPU share and peak resident memory of every process (read from /proc while it
runs).

    python benchmarks/bench_distributed.py --agents 3,10,30 --scales lockstep --duration 1000
    python benchmarks/bench_distributed.py --agents 3 --scales 1,10,20,50 --duration 300
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from common.config import load
from hsurf.launcher import Launcher, run_distributed
from hsurf.simulation import run_scenario, trajectory_csv

CLK = os.sysconf("SC_CLK_TCK")


def _sample(pid: int) -> tuple[float, int] | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        cpu = (int(stat[11]) + int(stat[12])) / CLK
        rss = 0
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1]) * 1024
        return cpu, rss
    except (OSError, IndexError, ValueError):
        return None


class ProcWatch:
    def __init__(self) -> None:
        self.stats: dict[str, dict[str, float]] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self, la: Launcher) -> None:
        t0 = time.monotonic()
        first: dict[str, float] = {}

        def loop() -> None:
            while not self._stop.is_set():
                for p in la.procs:
                    s = _sample(p.popen.pid)
                    if s is None:
                        continue
                    cpu, rss = s
                    first.setdefault(p.name, cpu)
                    st = self.stats.setdefault(p.name, {"cpu_s": 0.0, "rss_max_mb": 0.0})
                    st["cpu_s"] = cpu - first[p.name]
                    st["rss_max_mb"] = max(st["rss_max_mb"], rss / 2**20)
                    st["wall_s"] = time.monotonic() - t0
                self._stop.wait(0.5)

        self._thread = threading.Thread(target=loop, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join()


def compare(a: dict[str, Any], b: dict[str, Any], keys: tuple[str, ...]) -> dict[str, float]:
    out = {}
    for k in keys:
        va, vb = a.get(k), b.get(k)
        if va is None or vb is None or abs(vb) < 1e-9:
            continue
        out[k] = (va - vb) / abs(vb)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--agents", default="3")
    ap.add_argument("--scales", default="lockstep",
                    help="comma-separated: lockstep and/or time scales, e.g. lockstep,10,20")
    ap.add_argument("--repeats", type=int, default=1, help="runs per row (medians reported)")
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--behaviour", default="heb-milling")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    keys = ("mre_m", "sigma_m", "mu_m") if a.behaviour.endswith("milling") else (
        "mre_m", "mpe_m", "art_s")
    rows = []
    for n in [int(x) for x in a.agents.split(",")]:
        cfg = load(None, {"agents": n, "behaviour": a.behaviour, "duration_s": a.duration,
                          "seed": a.seed, "output.figure": False})
        for clock in a.scales.split(","):
            scale = None if clock == "lockstep" else float(clock)
            walls, virt_walls, startups, readies, identical = [], [], [], [], []
            events: list[Any] = []  # nodes dropped from / rejoining the barrier (lockstep)
            for _ in range(a.repeats):
                t0 = time.monotonic()
                same_order = run_scenario(cfg)  # side by side: same load on the machine
                virt_walls.append(time.monotonic() - t0)
                virt = same_order.metrics
                watch = ProcWatch()
                with tempfile.TemporaryDirectory() as d:
                    t0 = time.monotonic()
                    dist = run_distributed(cfg, Path(d), time_scale=scale, figure=False,
                                           ready=watch.start)
                    walls.append(time.monotonic() - t0)
                    watch.stop()
                    identical.append((Path(d) / "trajectory.csv").read_text()
                                     == trajectory_csv(same_order.swarm.recorder))
                startups.append(dist["distributed"]["startup_s"])
                readies.append(dist["distributed"].get("ready_s"))
                events += (dist["distributed"].get("lockstep") or {}).get("events", [])
            v_ranges = statistics.median(
                v["successes"] for v in virt["counters"]["schedule"].values())
            rel = compare(dist["run"], virt["run"], keys)
            wall, vwall = statistics.median(walls), statistics.median(virt_walls)
            row = {
                "agents": n, "clock": clock, "wall_s": round(wall, 1),
                "run_wall_s": round(vwall, 1), "ratio": round(wall / vwall, 2),
                "startup_s": round(statistics.median(startups), 2),
                "ready_s": (round(statistics.median(readies), 2) if None not in readies
                            else None),
                "identical_to_run": all(identical),
                "identical_runs": f"{sum(identical)} of {len(identical)}",
                "lockstep_events": events,
                "walls": [round(w, 1) for w in walls],
                "virtual": {k: virt["run"].get(k) for k in keys},
                "distributed": {k: dist["run"].get(k) for k in keys},
                "rel_diff": {k: round(v, 3) for k, v in rel.items()},
                "ranges_per_agent_run": v_ranges,
                "ranges_per_agent_sim": statistics.median(
                    v["successes"] for v in dist["distributed"]["schedule"].values())
                if dist["distributed"]["schedule"] else None,
                "processes": {k: {"cpu_pct": round(100 * v["cpu_s"] / max(v["wall_s"], 1e-9), 1),
                                  "rss_max_mb": round(v["rss_max_mb"], 1)}
                              for k, v in sorted(watch.stats.items())},
                "load_avg_1min": round(os.getloadavg()[0], 1),
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
    print("\n| agents | clock | hsurf sim wall (s) | start-up: tokens / first grant (s) | "
          "hsurf run wall (s) | ratio | "
          "byte-identical to hsurf run | "
          + " | ".join(f"{k} run / sim" for k in keys)
          + " | max rel. diff | ranges per agent run / sim | load |")
    print("|---|---|---|---|---|---|---|" + "---|" * len(keys) + "---|---|---|")
    for r in rows:
        cells = [f"{r['virtual'][k]:.3g} / {r['distributed'][k]:.3g}" for k in keys]
        worst = max((abs(v) for v in r["rel_diff"].values()), default=0.0)
        same = "yes" if r["identical_to_run"] else "no"
        print(f"| {r['agents']} | {r['clock']} | {r['wall_s']} {r['walls']} | "
              f"{r['startup_s']} / {r['ready_s']} | "
              f"{r['run_wall_s']} | {r['ratio']} | {same} | " + " | ".join(cells)
              + f" | {100 * worst:.0f}% | {r['ranges_per_agent_run']} / "
              f"{r['ranges_per_agent_sim']} | {r['load_avg_1min']} |")
    print("\nper process (last repeat): CPU % of one core, peak RSS MB")
    for r in rows:
        print(r["agents"], r["clock"], json.dumps(r["processes"]))


if __name__ == "__main__":
    main()
