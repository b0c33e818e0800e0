"""How the spread of a three-seed mean of ``hsurf run`` falls with the run's duration.

Runs ``hsurf run`` of the scenario ``benchmarks/hil_micromodem_doppler.py`` compares against
(``hsurf.hil.modem_scenario``'s Micro-Modem channel, HEB Fencing, 3 agents, pool profile) for
many seeds at the longest duration, and computes the Fencing metrics (Eqs. 16-19) of each run's
first ``W`` seconds for every window ``W`` of ``--windows`` from its ``trajectory.csv`` (the
first ``W`` seconds of a run are the run of ``W`` seconds: virtual time, the same draws). For
each metric and window it prints the 30-seed mean, the standard deviation of a three-seed mean
as a share of it (``sd(seed) / sqrt(3) / mean``), and the share of pairs of disjoint three-seed
triples whose means differ by more than 15 % (two three-seed means of one model: what a
15 % criterion on three seeds would wrongly fail). docs/benchmarks.md, the HIL section.

    python benchmarks/spread_by_duration.py --range-rate doppler --seeds 1-30 \
        --duration 6000 --windows 1000,3000,6000 --jobs 2
    python benchmarks/spread_by_duration.py --windows 1000,3000,6000 --trajectories \
        OUT/hil-1/try0 OUT/hil-2/try0 ...   (window metrics of existing runs, HIL ones too)
    python benchmarks/spread_by_duration.py --windows 6000,4000-6000 --compare \
        OUT/run-1,OUT/hil-1/try0 ... --reference /tmp/spread-by-duration/doppler-6000/windows.json
    python benchmarks/spread_by_duration.py --gaps OUT/hil-1/try0/bus.mcap ...

A window ``A-B`` is the stretch from ``A`` to ``B`` s. ``--gaps`` counts, per 1000 s, the
stretches over 4.5 s in which an agent's controller published no telemetry (no broadcast
heard: a starved HIL run) in a recorded HIL bus, and the agent-seconds they last.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import random
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from common.config import load
from common.metrics import aggregate_fencing, dips, fencing_metrics, range_error
from common.shapes import parse_shape
from hsurf.hil import modem_scenario
from hsurf.simulation import paired_by_time

KEYS = ("mre_m", "mpe_m", "art_s", "time_outside_frac", "dips")


def _seeds(s: str) -> list[int]:
    out: list[int] = []
    for part in s.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def _wk(w: Any) -> str:
    return w if isinstance(w, str) else f"{w:g}"


def run_one(range_rate: str, shape: str, duration: float, seed: int, out: Path,
            extra: tuple[str, ...] = ()) -> Path:
    """``hsurf run`` with the Micro-Modem channel and polls of ``modem_scenario`` (as the HIL
    benchmark's ``hsurf run`` side), then ``extra`` overrides; returns the output directory."""
    if (out / "trajectory.csv").exists():
        return out
    cfg = modem_scenario(load(None, {"agents": 3, "duration_s": duration, "profile": "pool",
                                     "range_rate": range_rate, "shape": shape, "seed": seed}),
                         "micromodem")
    sets = [x for k, v in cfg.channel.items() for x in ("--set", f"channel.{k}={v!r}")]
    sets += ["--set", f"scheduler.poll_every={cfg.scheduler.poll_every}",
             "--set", "output.figure=false"]
    sets += [x for kv in extra for x in ("--set", kv)]
    subprocess.run(["nice", "-n", "10", sys.executable, "-m", "hsurf.cli", "run", "--agents",
                    "3", "--profile", "pool", "--range-rate", range_rate, "--shape", shape,
                    "--duration", str(duration), "--seed", str(seed), "--out", str(out), *sets],
                   check=True, capture_output=True)
    return out


def window_metrics(run_dir: Path, windows: list[Any]) -> dict[Any, dict[str, Any]]:
    """Run-level Fencing metrics of the first ``W`` s of the run in ``run_dir`` (its
    ``trajectory.csv`` and ``scenario.json``), as ``hsurf.simulation.compute_metrics``; a
    window ``"A-B"`` is the stretch from ``A`` to ``B`` s (the dips within it)."""
    scen = json.loads((run_dir / "scenario.json").read_text())
    shape = parse_shape(scen["shape"])
    rows: dict[str, list[list[float]]] = {}
    with open(run_dir / "trajectory.csv") as f:
        next(f)
        for line in f:
            p = line.rstrip("\n").split(",")
            rows.setdefault(p[1], []).append([float(p[0]), float(p[2]), float(p[3])])
    arr = {n: np.array(r) for n, r in rows.items()}
    fl = arr["floater"]
    out: dict[float, dict[str, Any]] = {}
    for w in windows:
        lo, hi = (float(x) for x in w.split("-")) if isinstance(w, str) else (-1.0, w)
        per, all_dips = [], []
        for node in sorted(n for n in arr if n != "floater"):
            a = arr[node]
            ka = (a[:, 0] >= lo - 1e-9) & (a[:, 0] <= hi + 1e-9)
            kf = (fl[:, 0] >= lo - 1e-9) & (fl[:, 0] <= hi + 1e-9)
            t, x, y, fx, fy = paired_by_time({"t": a[ka, 0], "x": a[ka, 1], "y": a[ka, 2]},
                                             {"t": fl[kf, 0], "x": fl[kf, 1], "y": fl[kf, 2]})
            per.append(fencing_metrics(t, x, y, shape, fx, fy))
            all_dips.append(dips(t, range_error(x, y, shape, fx, fy)))
        out[w] = aggregate_fencing(per, all_dips)
    return out


def spread(vals: list[float], rng: random.Random, pairs: int = 20000) -> tuple[float, float,
                                                                               float]:
    """Mean, sd of a three-seed mean as a share of the mean, and the share of pairs of disjoint
    three-seed triples whose means differ by more than 15 % (of the first triple's mean)."""
    m = statistics.mean(vals)
    sd3 = statistics.stdev(vals) / math.sqrt(3) / m if m else math.nan
    n, over = 0, 0
    for _ in range(pairs):
        s = rng.sample(range(len(vals)), 6)
        a = statistics.mean(vals[i] for i in s[:3])
        b = statistics.mean(vals[i] for i in s[3:])
        if a:
            n += 1
            over += abs(b - a) / a > 0.15
    return m, sd3, over / n if n else math.nan


def compare(pairs: list[str], windows: list[float], reference: str | None) -> None:
    """Mean over the pairs of ``hsurf run`` / HIL per window; with ``reference``, the HIL mean
    against the many-seed mean of ``hsurf run`` in sds of a three-seed mean."""
    got = [(window_metrics(Path(r), windows), window_metrics(Path(h), windows))
           for r, h in (p.split(",") for p in pairs)]
    ref = json.loads(Path(reference).read_text()) if reference else None
    print(f"mean of {len(got)} pairs, hsurf run / HIL (HIL against run)"
          + (f"; HIL against the {len(ref)}-seed mean of hsurf run (in sds of a "
             f"{len(got)}-seed mean)" if ref else ""))
    print("| window (s) | " + " | ".join(KEYS) + " |")
    print("|---|" + "---|" * len(KEYS))
    for w in windows:
        cells = []
        for k in KEYS:
            r = statistics.mean(float(g[0][w][k]) for g in got)
            h = statistics.mean(float(g[1][w][k]) for g in got)
            c = f"{r:.3g} / {h:.3g} ({100 * (h - r) / r:+.0f} %)" if r else f"{r:.3g} / {h:.3g}"
            if ref:
                vals = [float(v[_wk(w)][k]) for v in ref.values()]
                m, sd = statistics.mean(vals), statistics.stdev(vals) / math.sqrt(len(got))
                c += f"; {100 * (h - m) / m:+.0f} % of {m:.3g} ({(h - m) / sd:+.1f} sd)"
            cells.append(c)
        print(f"| {_wk(w)} | " + " | ".join(cells) + " |")


def gaps(mcap: Path, limit_s: float = 4.5) -> tuple[list[int], list[float]]:
    """Per 1000 s of simulated time: the agents' telemetry gaps over ``limit_s`` and their
    summed length (agent-seconds), from a recorded bus."""
    from hsurf.recording import read_mcap

    ts: dict[str, list[float]] = {}
    for r in read_mcap(mcap):
        parts = r.topic.split("/")
        if len(parts) > 3 and parts[2] == "telemetry" and parts[-1] == "controller" \
                and "t" in r.data:
            ts.setdefault(parts[3], []).append(float(r.data["t"]))
    n: list[int] = []
    lost: list[float] = []
    for t in ts.values():
        t.sort()
        for x, y in itertools.pairwise(t):
            if y - x > limit_s:
                b = int(x // 1000)
                while len(n) <= b:
                    n.append(0)
                    lost.append(0.0)
                n[b] += 1
                lost[b] += y - x
    return n, lost


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--range-rate", default="doppler", choices=("doppler", "fused"))
    ap.add_argument("--seeds", default="1-30", help="e.g. 1-30 or 1,2,3")
    ap.add_argument("--duration", type=float, default=6000.0)
    ap.add_argument("--windows", default="1000,3000,6000")
    ap.add_argument("--shape", default="circle:30")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default="/tmp/spread-by-duration")
    ap.add_argument("--trajectories", nargs="*", default=None,
                    help="window metrics of these run directories instead (no runs)")
    ap.add_argument("--compare", nargs="*", default=None, metavar="RUN_DIR,HIL_DIR",
                    help="per window, the mean over these pairs of hsurf run / HIL, and the HIL "
                    "mean against the seeds' mean of --reference (a windows.json of this script)")
    ap.add_argument("--reference", default=None)
    ap.add_argument("--gaps", nargs="*", default=None, metavar="BUS_MCAP")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                    help="an override after modem_scenario's, e.g. channel.tx_latency_s=0.124438")
    ap.add_argument("--tag", default="", help="a name for the runs' directory (with --set)")
    a = ap.parse_args()
    windows: list[Any] = [w if "-" in w else float(w) for w in a.windows.split(",")]
    if a.gaps is not None:
        for m in a.gaps:
            n, lost = gaps(Path(m))
            print(m, "telemetry gaps > 4.5 s per 1000 s:", n, "agent-seconds:",
                  [round(x) for x in lost])
        return
    if a.compare is not None:
        compare(a.compare, windows, a.reference)
        return
    if a.trajectories is not None:
        for d in a.trajectories:
            for w, m in window_metrics(Path(d), windows).items():
                print(d, _wk(w), " ".join(f"{k}={m[k]:.4g}" for k in KEYS))
        return
    root = Path(a.out) / f"{a.range_rate}-{a.duration:g}{'-' + a.tag if a.tag else ''}"
    seeds = _seeds(a.seeds)
    with ThreadPoolExecutor(a.jobs) as ex:
        dirs = list(ex.map(lambda s: run_one(a.range_rate, a.shape, a.duration, s,
                                             root / f"seed-{s}", tuple(a.set)), seeds))
    per_seed = [window_metrics(d, windows) for d in dirs]
    by_seed = {str(s): {_wk(w): m for w, m in pw.items()}
               for s, pw in zip(seeds, per_seed, strict=True)}
    (root / "windows.json").write_text(json.dumps(by_seed))
    rng = random.Random(0)
    print(f"{a.range_rate}, {len(seeds)} seeds, windows {a.windows}; per metric: "
          f"{len(seeds)}-seed mean / sd of a 3-seed mean (% of mean) / P(two 3-seed means "
          "differ > 15 %)")
    print("| window (s) | " + " | ".join(KEYS) + " |")
    print("|---|" + "---|" * len(KEYS))
    for w in windows:
        cells = []
        for k in KEYS:
            mu, sd3, p = spread([float(ps[w][k]) for ps in per_seed], rng)
            cells.append(f"{mu:.3g} / {100 * sd3:.0f} % / {100 * p:.0f} %")
        print(f"| {_wk(w)} | " + " | ".join(cells) + " |")
    for w in windows:  # the first three seeds, the HIL benchmark's
        print(f"seeds {seeds[:3]}, window {_wk(w)}: " + ", ".join(
            f"{k} {statistics.mean(float(ps[w][k]) for ps in per_seed[:3]):.4g}" for k in KEYS))


if __name__ == "__main__":
    main()
