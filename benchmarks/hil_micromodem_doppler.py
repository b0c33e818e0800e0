"""Micro-Modem hardware in the loop with the Doppler or fused range rate, against ``hsurf run``.

For each seed, runs ``hsurf run`` (one process, virtual time) and ``hsurf sim --hil
--hil-modem micromodem`` (``run_distributed``, what ``hsurf sim`` calls, with a longer start-up
delay for a loaded machine, and up to three attempts when the nodes are not up in time) of HEB
Fencing, 3 agents, pool profile, circle 15 m (``--shape``, ``--duration``, ``--profile``,
``--set``), and prints the metrics side by side with the Floater's ping attempts and answered
share (docs/benchmarks.md). Both runs are of the scenario ``hsurf sim --hil --hil-modem
micromodem`` runs (``hsurf.hil.modem_scenario``): the Micro-Modem's 0.1 m/s Doppler and its
status mini-packet's airtime in ``hsurf run`` too.

    python benchmarks/hil_micromodem_doppler.py --range-rate fused --seeds 1,2,3 --scale 1.5
    python benchmarks/hil_micromodem_doppler.py --range-rate doppler --shape circle:30 \
        --duration 1000        (the paper's set-up)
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
from hsurf.hil import modem_scenario
from hsurf.launcher import run_distributed

KEYS = ("mre_m", "mpe_m", "art_s", "time_outside_frac", "dips")


def _overrides(a: argparse.Namespace, seed: int) -> dict[str, Any]:
    o: dict[str, Any] = {"agents": 3, "duration_s": a.duration, "profile": a.profile,
                         "range_rate": a.range_rate, "shape": a.shape, "seed": seed}
    for kv in a.set:
        k, _, v = kv.partition("=")
        o[k] = cli_value(v)
    return o


def _hsurf_run(a: argparse.Namespace, seed: int, out: Path) -> dict[str, Any]:
    """``hsurf run`` of the scenario the HIL run runs (``hsurf.hil.modem_scenario``: the
    Micro-Modem's Doppler resolution, status mini-packet airtime, reception latency and status
    polls), by ``--set``."""
    cfg = modem_scenario(load(None, _overrides(a, seed)), "micromodem")
    sets = [x for kv in a.set for x in ("--set", kv)]
    sets += [x for k, v in cfg.channel.items() for x in ("--set", f"channel.{k}={v!r}")]
    # the Micro-Modem Floater's status polls (modem_scenario: scheduler.poll_every 10), which the
    # HIL Floater makes too (hsurf.hil.prepare writes it into its [modem] status_poll_every)
    sets += ["--set", f"scheduler.poll_every={cfg.scheduler.poll_every}"]
    subprocess.run([sys.executable, "-m", "hsurf.cli", "run", "--agents", "3", "--profile",
                    a.profile, "--range-rate", a.range_rate, "--shape", a.shape, "--duration",
                    str(a.duration), "--seed", str(seed), "--out", str(out), *sets],
                   check=True, capture_output=True)
    return dict(json.loads((out / "metrics.json").read_text()))


def _hil(a: argparse.Namespace, seed: int, out: Path) -> dict[str, Any]:
    cfg = load(None, _overrides(a, seed))
    for attempt in range(3):
        try:
            d = out / f"try{attempt}"
            return run_distributed(cfg, d, time_scale=a.scale, start_delay_s=40.0,
                                   hil="micromodem", record=d / "bus.mcap" if a.record else None)
        except Exception as e:  # the nodes not up in time on a loaded machine: try again
            if "stopped by SIG" in str(e):  # stopped by hand: stop
                raise SystemExit(f"seed {seed}: {e}") from e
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
    ap.add_argument("--record", action="store_true",
                    help="record every bus sample of each HIL run to <out>/hil-N/tryK/bus.mcap")
    a = ap.parse_args()
    root = Path(a.out or tempfile.mkdtemp(prefix="hil-mm-"))
    runs, hils = [], []
    for seed in (int(s) for s in a.seeds.split(",")):
        full = _hsurf_run(a, seed, root / f"run-{seed}")
        r = full["run"]
        run_attempts = sum(s["attempts"] for s in full["counters"]["schedule"].values())
        met = _hil(a, seed, root / f"hil-{seed}")
        h = met["run"]
        sched = met["distributed"]["schedule"]
        runs.append(r)
        hils.append(h)
        print(f"| {seed}, {a.range_rate} | "
              + " | ".join(f"{r[k]:.3g} / {h[k]:.3g}" for k in KEYS)
              + f" | {run_attempts} / {sum(s['attempts'] for s in sched.values())} | "
              f"{100 * statistics.mean(s['success_rate'] for s in sched.values()):.0f} % |",
              flush=True)
    ma = {k: statistics.mean(x[k] for x in runs) for k in KEYS}
    mb = {k: statistics.mean(x[k] for x in hils) for k in KEYS}
    print(f"| mean, {a.range_rate} | " + " | ".join(
        f"{ma[k]:.3g} / {mb[k]:.3g} ({100 * (mb[k] - ma[k]) / ma[k]:+.0f} %)" for k in KEYS)
        + " | | |")
    print(f"columns: {', '.join(KEYS)}, attempts hsurf run / HIL, answered HIL; out {root}")


if __name__ == "__main__":
    main()
