"""Packet loss 0-60 %: HEB and RVB Fencing, MRE and ART against loss, and the failsafe.

Every run is ``hsurf.simulation.run_scenario`` under virtual time (deterministic for a seed):
the paper's scenario (3 agents, circle 30 m, ``paper`` profile, 1000 s) with
``channel.loss_base`` set to the loss of every packet (ping, answer and broadcast alike), so a
range update needs three packets through: ``(1 - loss) ** 3`` of the attempts succeed. For
each loss it reports MRE, MPE and ART (paper Eqs. 16-18, from the true tracks), the range
updates per agent, how often the failsafe took over (no valid range for
``controller.failsafe_timeout_s``) and the fraction of agent time spent in it.

    python benchmarks/loss_sweep.py --seeds 3 --out out/loss_sweep
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path
from typing import Any

from common.config import load
from hsurf.simulation import run_scenario

LOSSES = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
BEHAVIOURS = ("heb-fencing", "rvb-fencing")


def one(behaviour: str, loss: float, seed: int, duration: float, agents: int) -> dict[str, Any]:
    cfg = load(None, {"behaviour": behaviour, "agents": agents, "duration_s": duration,
                      "seed": seed, "channel.loss_base": loss, "output.figure": False})
    res = run_scenario(cfg)
    run = res.metrics["run"]
    fs_time = 0.0
    entries = 0
    for a in res.swarm.agents:
        t_in = None
        for t, state, _why in a.failsafe_log:
            if state == "failsafe":
                t_in, entries = t, entries + 1
            elif t_in is not None:
                fs_time, t_in = fs_time + t - t_in, None
        if t_in is not None:
            fs_time += duration - t_in
    ups = res.metrics["counters"]["range_updates_per_agent"].values()
    return {"mre_m": run["mre_m"], "mpe_m": run["mpe_m"], "art_s": run["art_s"],
            "dips": run["dips"], "updates_per_agent": statistics.mean(ups),
            "failsafe_entries": entries, "failsafe_frac": fs_time / (duration * agents)}


def sweep(seeds: int, duration: float, agents: int) -> dict[str, Any]:
    out: dict[str, Any] = {"duration_s": duration, "agents": agents, "seeds": seeds, "rows": []}
    for behaviour in BEHAVIOURS:
        for loss in LOSSES:
            runs = [one(behaviour, loss, s, duration, agents) for s in range(1, seeds + 1)]
            row = {"behaviour": behaviour, "loss": loss}
            for k in runs[0]:
                row[k] = statistics.mean(r[k] for r in runs)
            row["mre_max_m"] = max(r["mre_m"] for r in runs)
            out["rows"].append(row)
            print(f"{behaviour:12s} loss {loss:.0%}: MRE {row['mre_m']:.2f} m (max "
                  f"{row['mre_max_m']:.2f}), ART {row['art_s']:.1f} s, updates "
                  f"{row['updates_per_agent']:.0f}, failsafe {row['failsafe_entries']:.1f} x, "
                  f"{row['failsafe_frac']:.1%} of the time", flush=True)
    return out


def markdown(res: dict[str, Any]) -> str:
    lines = ["| behaviour | loss | MRE (m), mean / max | MPE (m) | ART (s) | dips | range updates "
             "per agent | failsafe entries per run | time in failsafe |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        lines.append(f"| {r['behaviour']} | {r['loss']:.0%} | {r['mre_m']:.2f} / "
                     f"{r['mre_max_m']:.2f} | {r['mpe_m']:.2f} | {r['art_s']:.1f} | "
                     f"{r['dips']:.0f} | {r['updates_per_agent']:.0f} | "
                     f"{r['failsafe_entries']:.1f} | {r['failsafe_frac']:.1%} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=1000.0)
    ap.add_argument("--agents", type=int, default=3)
    ap.add_argument("--out", default="out/loss_sweep")
    a = ap.parse_args()
    t0 = time.perf_counter()
    res = sweep(a.seeds, a.duration, a.agents)
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "loss_sweep.json").write_text(json.dumps(res, indent=2) + "\n")
    (out / "loss_sweep.md").write_text(markdown(res))
    print(markdown(res))
    print(f"{res['wall_s']} s; wrote {out}/loss_sweep.json and loss_sweep.md")


if __name__ == "__main__":
    main()
