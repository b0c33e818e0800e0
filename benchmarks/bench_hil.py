"""Hardware in the loop against pure simulation: the same scenario through the real serial drivers.

For each seed, runs ``hsurf sim`` (every service its own process over Zenoh, the emulator serving
the modem and vehicle keys) and ``hsurf sim --hil`` (the same processes, but every node's modem,
ESP32 and GPS are emulated devices on ptys, driven by the real serial drivers) and reports the
run's metrics side by side, with the scheduler's ranging attempts and success rate, and the
relative differences.

    python benchmarks/bench_hil.py --behaviour heb-milling --agents 3 --seeds 1,2 --modem s2c
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path
from typing import Any

from common.config import load
from hsurf.launcher import run_distributed


def _summary(met: dict[str, Any]) -> dict[str, Any]:
    sched = met["distributed"]["schedule"]
    return {**met["run"],
            "attempts": sum(s["attempts"] for s in sched.values()),
            "success_rate": statistics.mean(s["success_rate"] for s in sched.values())}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--behaviour", default="heb-milling")
    ap.add_argument("--agents", type=int, default=3)
    ap.add_argument("--seeds", default="1,2")
    ap.add_argument("--duration", type=float, default=1000.0)
    ap.add_argument("--scale", type=float, default=10.0)
    ap.add_argument("--modem", default="s2c", choices=("s2c", "micromodem"))
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(a.out or tmp)
        for seed in (int(s) for s in a.seeds.split(",")):
            cfg = load(None, {"behaviour": a.behaviour, "agents": a.agents, "seed": seed,
                              "duration_s": a.duration, "output.figure": False})
            sim = run_distributed(cfg, base / f"sim-{seed}", time_scale=a.scale)
            hil = run_distributed(cfg, base / f"hil-{seed}", time_scale=a.scale, hil=a.modem)
            rows.append({"seed": seed, "sim": _summary(sim), "hil": _summary(hil)})
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
