"""Micro-Modem hardware in the loop with the Doppler or fused range rate, against ``hsurf run``.

For each seed, runs ``hsurf run`` (one process, virtual time) and ``hsurf sim --hil
--hil-modem micromodem`` (``run_distributed``, what ``hsurf sim`` calls, with a longer start-up
delay for a loaded machine, and up to three attempts when the nodes are not up in time) of HEB
Fencing, 3 agents, pool profile, circle 15 m, and prints the metrics side by side with the
Floater's ping attempts and answered share (docs/benchmarks.md).

    python benchmarks/hil_micromodem_doppler.py --range-rate fused --seeds 1,2,3 --scale 1.5
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from common.config import cli_value, load
from hsurf.launcher import run_distributed

KEYS = ("mre_m", "mpe_m", "art_s", "time_outside_frac", "dips")


def _hsurf_run(a: argparse.Namespace, seed: int, out: Path) -> dict[str, Any]:
    sets = [x for kv in a.set for x in ("--set", kv)]
    subprocess.run([sys.executable, "-m", "hsurf.cli", "run", "--agents", "3", "--profile",
                    a.profile, "--range-rate", a.range_rate, "--shape", a.shape, "--duration",
                    str(a.duration), "--seed", str(seed), "--out", str(out), *sets],
                   check=True, capture_output=True)
    return json.loads((out / "metrics.json").read_text())["run"]


def _hil(a: argparse.Namespace, seed: int, out: Path) -> dict[str, Any]:
    overrides: dict[str, Any] = {"agents": 3, "duration_s": a.duration, "profile": a.profile,
                                 "range_rate": a.range_rate, "shape": a.shape, "seed": seed}
    for kv in a.set:
        k, _, v = kv.partition("=")
        overrides[k] = cli_value(v)
    cfg = load(None, overrides)
    scale = a.scale
    for attempt in range(3):
        try:
            return run_distributed(cfg, out / f"try{attempt}", time_scale=scale,
                                   start_delay_s=40.0, hil="micromodem")
        except Exception as e:  # the nodes not up in time on a loaded machine: try again
            print(f"seed {seed}: attempt {attempt} failed: {e}", file=sys.stderr)
    raise SystemExit(f"seed {seed}: no HIL run in three attempts")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--range-rate", default="doppler", choices=("doppler", "fused"))
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--scale", type=float, default=1.5)
    ap.add_argument("--shape", default="circle:15")
    ap.add_argument("--profile", default="pool")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                    help="a scenario override for both runs, as hsurf run --set")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    root = Path(a.out or tempfile.mkdtemp(prefix="hil-mm-"))
    runs, hils = [], []
    for seed in (int(s) for s in a.seeds.split(",")):
        r = _hsurf_run(a, seed, root / f"run-{seed}")
        met = _hil(a, seed, root / f"hil-{seed}")
        h = met["run"]
        sched = met["distributed"]["schedule"]
        runs.append(r)
        hils.append(h)
        print(f"| {seed}, {a.range_rate} | "
              + " | ".join(f"{r[k]:.3g} / {h[k]:.3g}" for k in KEYS)
              + f" | {sum(s['attempts'] for s in sched.values())} | "
              f"{100 * statistics.mean(s['success_rate'] for s in sched.values()):.0f} % |",
              flush=True)
    ma = {k: statistics.mean(x[k] for x in runs) for k in KEYS}
    mb = {k: statistics.mean(x[k] for x in hils) for k in KEYS}
    print(f"| mean, {a.range_rate} | " + " | ".join(
        f"{ma[k]:.3g} / {mb[k]:.3g} ({100 * (mb[k] - ma[k]) / ma[k]:+.0f} %)" for k in KEYS)
        + " | | |")


if __name__ == "__main__":
    main()
