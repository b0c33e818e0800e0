"""Robustness: every behaviour over shapes, sizes, swarm sizes, packet loss and seeds.

Each run is one ``hsurf run`` scenario (``paper`` profile, virtual time, the lockstep order of
events, passed explicitly; the defaults of this code: turn-back RVB Fencing, tracked HEB
Milling, failsafes that follow the cycle) with
``channel.loss_base`` the loss of every packet. Per run, from the true tracks (common/metrics.py):

* fencing: the worst excursion past the boundary of any agent (``r - R_d``, unfinished
  excursions included), the share of agent time outside, the longest time any agent spent
  outside in one go, and the paper's MRE / MPE / ART (completed dips only);
* milling: MRE, mu, sigma (Eqs. 20-22, from the first reach of the path) and the agents that
  reached it;
* both: the share of agent time spent in the failsafe.

Cells are ``behaviour x shape x agents x loss``; each cell runs ``--seeds`` seeds. RVB is
range-only and runs on circles only. Results go to ``OUT/runs.jsonl`` as they come (a partial
study survives), then ``OUT/robustness.json`` and the markdown table of docs/robustness.md.

Usage: ``python benchmarks/robustness.py --out docs/figures/robustness [--seeds 10]
[--duration 300] [--jobs 2] [--sizes 1,3,10,30] [--behaviours heb-fencing,...]``; runs go seed
by seed (a grid stopped early has every cell with fewer seeds; started again it runs only what
is missing). ``--big N`` adds N agents on circle 30 m at 0 and 10 % loss (2 seeds).
``--explain BEHAVIOUR SHAPE AGENTS LOSS SEED [--set KEY=VALUE]``: one run, each agent's figures
and the worst agent's timeline (how the defects of docs/robustness.md were found).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

BEHAVIOURS = ("rvb-fencing", "heb-fencing", "rvb-milling", "heb-milling")
CIRCLES = ("circle:10", "circle:20", "circle:30", "circle:60")
OTHERS = ("square:60", "star:30,10", "ellipse:40,20")
LOSSES = (0.0, 0.1, 0.3)
# The order of the events of one instant: the distributed lockstep run's, the lead's choice of
# the in-process default; passed explicitly so that the grid does not depend on that default.
ORDER = "lockstep"


def run_one(job: dict[str, Any]) -> dict[str, Any]:
    from common.config import load
    from hsurf.simulation import run_scenario

    over = {"behaviour": job["behaviour"], "shape": job["shape"], "agents": job["agents"],
            "seed": job["seed"], "duration_s": job["duration"],
            "channel.loss_base": job["loss"], "output.figure": False}
    t0 = time.perf_counter()
    met = run_scenario(load(None, over), order=job.get("order", ORDER)).metrics
    wall = time.perf_counter() - t0
    run, c = met["run"], met["counters"]
    fs = sum(c["failsafe_time_s_per_agent"].values()) / (job["agents"] * job["duration"])
    out: dict[str, Any] = {**job, "wall_s": wall, "failsafe_frac": fs}
    if job["behaviour"].endswith("fencing"):
        out.update({k: run.get(k) for k in ("worst_excursion_m", "longest_outside_s",
                                             "time_outside_frac", "mre_m", "mpe_m", "art_s",
                                             "dips")})
    else:
        out.update({k: run.get(k) for k in ("mre_m", "mu_m", "sigma_m", "agents_reached")})
    return out


def explain(behaviour: str, shape: str, agents: int, loss: float, seed: int,
            duration: float, sets: list[str]) -> None:
    """One run, per agent: its longest time outside and worst excursion (fencing) or MRE
    (milling), and for the worst agent every range it acted on around its longest excursion:
    when it came, when it was measured, the measured and true range, the true bearing, the
    controller's bearing estimate and its command. How the defects of issue 12 were found."""
    import math

    import numpy as np

    from agent import service as svc
    from common.config import cli_value, load
    from hsurf.simulation import run_scenario

    log: dict[str, list[tuple[Any, ...]]] = {}
    act = svc.AgentService._act

    def logged(self: Any, upd: Any, t_range: float) -> None:
        act(self, upd, t_range)
        c = self.controller
        log.setdefault(self.node, []).append((self.clock.now(), upd.t, upd.range_m,
                                              getattr(c, "_outside", None),
                                              getattr(c, "_theta", None), self.heading_cmd))

    svc.AgentService._act = logged  # type: ignore[method-assign]
    over: dict[str, Any] = {"behaviour": behaviour, "shape": shape, "agents": agents,
                            "seed": seed, "duration_s": duration, "channel.loss_base": loss,
                            "output.figure": False}
    for kv in sets:
        k, v = kv.split("=", 1)
        over[k] = cli_value(v)
    res = run_scenario(load(None, over), order=ORDER)
    svc.AgentService._act = act  # type: ignore[method-assign]
    per = res.metrics["per_agent"]
    fencing = behaviour.endswith("fencing")
    key = "longest_outside_s" if fencing else "mre_m"
    order = sorted(per, key=lambda n: -(per[n].get(key) or 0.0))
    fs = res.metrics["counters"]["failsafe_time_s_per_agent"]
    for n in order:
        a = per[n]
        print(n, " ".join(f"{k}={a[k]:.3g}" for k in ("longest_outside_s", "worst_excursion_m",
                                                     "mre_m", "mu_m", "sigma_m")
                          if isinstance(a.get(k), float)), f"failsafe={fs[n]:.0f}s")
    worst = order[0]
    tr = res.swarm.recorder.arrays(worst)
    t, r = tr["t"], np.hypot(tr["x"], tr["y"])
    th = np.degrees(np.arctan2(tr["y"], tr["x"])) % 360
    print(f"\n{worst}: ranges it acted on (now, measured at, r measured, r true, outside, "
          "theta est, theta true, command)")
    for now, tm, rm, out, theta, cmd in log.get(worst, []):
        i = min(int(np.searchsorted(t, now)), len(t) - 1)
        est = "-" if theta is None else f"{math.degrees(theta) % 360:.0f}"
        c = "-" if cmd is None else f"{math.degrees(cmd) % 360:.0f}"
        print(f"{now:7.1f} {tm:7.1f} {rm:6.2f} {r[i]:6.2f} {out!s:5} {est:>4} {th[i]:4.0f} {c:>4}")


def jobs_for(a: argparse.Namespace) -> list[dict[str, Any]]:
    sizes = [int(s) for s in a.sizes.split(",")]
    jobs = []
    for b in a.behaviours.split(","):
        shapes = CIRCLES if b.startswith("rvb") else CIRCLES + OTHERS
        for shape in shapes:
            for n in sizes:
                for loss in LOSSES:
                    for seed in range(1, a.seeds + 1):
                        jobs.append({"behaviour": b, "shape": shape, "agents": n, "loss": loss,
                                     "seed": seed, "duration": a.duration, "order": ORDER})
        if a.big:
            for loss in (0.0, 0.1):
                for seed in (1, 2):
                    jobs.append({"behaviour": b, "shape": "circle:30", "agents": a.big,
                                 "loss": loss, "seed": seed, "duration": a.duration,
                                 "order": ORDER})
    return jobs


def _key(r: dict[str, Any]) -> tuple[str, str, int, float]:
    return (r["behaviour"], r["shape"], r["agents"], r["loss"])


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    cells: dict[tuple[str, str, int, float], list[dict[str, Any]]] = {}
    for r in rows:
        cells.setdefault(_key(r), []).append(r)
    out = []
    order = {b: i for i, b in enumerate(BEHAVIOURS)}
    for k in sorted(cells, key=lambda k: (order.get(k[0], 9), k[1], k[2], k[3])):
        rs = cells[k]
        s: dict[str, Any] = {"behaviour": k[0], "shape": k[1], "agents": k[2], "loss": k[3],
                             "seeds": len(rs),
                             "failsafe_frac": statistics.mean(r["failsafe_frac"] for r in rs)}
        if k[0].endswith("fencing"):
            s["worst_excursion_m"] = max(r["worst_excursion_m"] for r in rs)
            s["longest_outside_s"] = max(r["longest_outside_s"] for r in rs)
            s["time_outside_frac"] = statistics.median(r["time_outside_frac"] for r in rs)
            s["runs_outside_60s"] = sum(r["longest_outside_s"] > 60.0 for r in rs)
        else:
            mre = [r["mre_m"] for r in rs if r["mre_m"] is not None]
            s["mre_m"] = statistics.median(mre) if mre else None
            s["mre_max_m"] = max(mre) if mre else None
            mu = [r["mu_m"] for r in rs if r["mu_m"] is not None]
            sg = [r["sigma_m"] for r in rs if r["sigma_m"] is not None]
            s["mu_m"] = statistics.median(mu) if mu else None
            s["sigma_m"] = statistics.median(sg) if sg else None
            s["reached"] = f"{sum(r['agents_reached'] for r in rs)}/{len(rs) * k[2]}"
        out.append(s)
    return out


def _f(v: Any, d: int = 3) -> str:
    return "-" if v is None else f"{v:.{d}g}"


def markdown(summary: list[dict[str, Any]]) -> str:
    fen = [s for s in summary if s["behaviour"].endswith("fencing")]
    mil = [s for s in summary if s["behaviour"].endswith("milling")]
    lines = ["| behaviour | shape | agents | loss | seeds | worst excursion (m) | time outside "
             "(median) | longest outside (s) | runs > 60 s outside | time in failsafe |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for s in fen:
        lines.append(f"| {s['behaviour']} | {s['shape']} | {s['agents']} | {s['loss']:.0%} | "
                     f"{s['seeds']} | {_f(s['worst_excursion_m'])} | "
                     f"{s['time_outside_frac']:.1%} | {_f(s['longest_outside_s'])} | "
                     f"{s['runs_outside_60s']} | {s['failsafe_frac']:.1%} |")
    lines += ["", "| behaviour | path | agents | loss | seeds | MRE median (max) (m) | mu (m) | "
              "sigma (m) | agents reached | time in failsafe |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for s in mil:
        lines.append(f"| {s['behaviour']} | {s['shape']} | {s['agents']} | {s['loss']:.0%} | "
                     f"{s['seeds']} | {_f(s['mre_m'])} ({_f(s['mre_max_m'])}) | "
                     f"{_f(s['mu_m'])} | {_f(s['sigma_m'])} | {s['reached']} | "
                     f"{s['failsafe_frac']:.1%} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="docs/figures/robustness")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--sizes", default="1,3,10,30")
    ap.add_argument("--big", type=int, default=0)
    ap.add_argument("--behaviours", default=",".join(BEHAVIOURS))
    ap.add_argument("--summarise-only", action="store_true",
                    help="rebuild robustness.json and the table from runs.jsonl")
    ap.add_argument("--explain", nargs=5, metavar=("BEHAVIOUR", "SHAPE", "AGENTS", "LOSS", "SEED"),
                    help="one run: per-agent figures and the worst agent's timeline")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="with --explain: a scenario override (e.g. controller.fence_guard=false)")
    a = ap.parse_args()
    if a.explain:
        b, shape, n, loss, seed = a.explain
        explain(b, shape, int(n), float(loss), int(seed), a.duration, a.set)
        return
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "runs.jsonl"
    if not a.summarise_only:
        jobs = jobs_for(a)
        done = set()
        if log.exists():
            for line in log.read_text().splitlines():
                r = json.loads(line)
                done.add((*_key(r), r["seed"], r["duration"], r.get("order", "asyncio")))
        jobs = [j for j in jobs if (j["behaviour"], j["shape"], j["agents"], j["loss"],
                                    j["seed"], j["duration"], j["order"]) not in done]
        # Seed by seed, so that a grid stopped early has every cell with fewer seeds.
        jobs.sort(key=lambda j: (j["seed"], -j["agents"]))
        t0 = time.perf_counter()
        with ProcessPoolExecutor(max_workers=a.jobs) as ex, log.open("a") as f:
            futs = [ex.submit(run_one, j) for j in jobs]
            for i, fu in enumerate(as_completed(futs), 1):
                f.write(json.dumps(fu.result()) + "\n")
                f.flush()
                print(f"\r{i}/{len(jobs)} runs, {time.perf_counter() - t0:.0f} s", end="",
                      flush=True)
        print()
    rows = [r for r in map(json.loads, log.read_text().splitlines())
            if r.get("order", "asyncio") == ORDER]
    summary = summarise(rows)
    (out / "robustness.json").write_text(json.dumps({"summary": summary}, indent=1) + "\n")
    table = markdown(summary)
    (out / "robustness.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()
