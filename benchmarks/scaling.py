"""Scaling study: HEB Fencing MRE, MPE and ART against the number of agents, per range-rate source.

Set-up: the paper's simulation (Table 3: f_x = 0.5 N, circle 30 m, 1000 s, the ``paper``
channel profile, the TDMA protocol of Fig. 9) with Doppler switched on by override
(``channel.doppler = true``): the ``paper`` profile's documented Doppler figures, which are the
pool's, 0.05 m/s noise and 0.01 m/s resolution. Ranges stay noiseless, as in the paper's
simulator, so the differenced method degrades only through the 1 / N update rate.

For each swarm size (1, 3, 5, 10, 20, 50) and source (``differenced``, ``doppler``, ``fused``):
several seeds (fewer at 50 agents, whose runs are slow); the median over seeds of the run metrics
(MRE = largest excursion of any agent, MPE, ART; Eqs. 16-18), with the min-max, plus the median
of the per-agent MRE (a swarm of 10 has 10 times more dips, so its largest one is larger even at
equal per-agent behaviour). An ablation at 10 agents runs ``doppler`` without carrying the own
range forward by the Doppler (``controller.carry_range = false``). Wall time and bus messages of
every run are kept.

Writes ``OUT/scaling.json``, ``OUT/scaling.png`` and prints the markdown table of
``docs/scaling.md``. Two worker processes (``--jobs``): the whole study takes about 10 minutes
on this project's 2-core machine.
Usage: ``python benchmarks/scaling.py [--out docs/figures/scaling] [--seeds 5] [--seeds-large 2]``
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

SIZES = (1, 3, 5, 10, 20, 50, 127)
SOURCES = ("differenced", "doppler", "fused")
PAPER_1 = {"mre_m": 1.458, "mpe_m": 0.698, "art_s": 8.437}  # Table 6, 1 agent
METRICS = ("mre_m", "mpe_m", "art_s")


def run_one(job: tuple[int, str, int, float, dict[str, Any]]) -> dict[str, Any]:
    from common.config import load
    from hsurf.simulation import run_scenario

    n, source, seed, duration, extra = job
    over = {"agents": n, "duration_s": duration, "seed": seed, "range_rate": source,
            "channel.doppler": True, "output.figure": False, **extra}
    t0 = time.perf_counter()
    met = run_scenario(load(None, over)).metrics
    wall = time.perf_counter() - t0
    per = [a["mre_m"] for a in met["per_agent"].values() if a.get("dips")]
    c = met["counters"]
    return {"agents": n, "source": source, "seed": seed, "extra": extra, "run": met["run"],
            "per_agent_mre_m": per, "wall_s": wall,
            "failsafe_entries": sum(e["no_range"] + e["abort_radius"]
                                    for e in c["failsafe_entries_per_agent"].values()),
            "failsafe_time_s": sum(c["failsafe_time_s_per_agent"].values()),
            "failsafe_timeout_s": max(t or 0.0 for t in c["failsafe_timeout_s_per_agent"].values()),
            "bus_messages": met["counters"]["bus_messages"]}


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    groups: dict[tuple[int, str, str], list[dict[str, Any]]] = {}
    for r in rows:
        tag = "carry_range=false" if r["extra"] else ""
        groups.setdefault((r["agents"], r["source"], tag), []).append(r)
    out = []
    for (n, source, tag), rs in sorted(groups.items(), key=lambda kv: (kv[0][2], kv[0][1],
                                                                       kv[0][0])):
        ok = [r for r in rs if r["run"]["dips"]]
        s: dict[str, Any] = {"agents": n, "source": source, "variant": tag, "seeds": len(rs),
                             "seeds_with_dips": len(ok)}
        for k in METRICS:
            vals = [r["run"][k] for r in ok]
            s[k] = statistics.median(vals) if vals else None
            s[k + "_min"] = min(vals) if vals else None
            s[k + "_max"] = max(vals) if vals else None
        per = [x for r in rs for x in r["per_agent_mre_m"]]
        s["per_agent_mre_m"] = statistics.median(per) if per else None
        s["wall_s"] = statistics.median(r["wall_s"] for r in rs)
        s["failsafe_entries"] = sum(r["failsafe_entries"] for r in rs)
        s["failsafe_time_s"] = sum(r["failsafe_time_s"] for r in rs)
        s["failsafe_timeout_s"] = max(r["failsafe_timeout_s"] for r in rs)
        s["bus_messages"] = statistics.median(r["bus_messages"] for r in rs)
        out.append(s)
    return out


def plot(summary: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.3))
    titles = {"mre_m": "MRE (m)", "mpe_m": "MPE (m)", "art_s": "ART (s)"}
    for ax, k in zip(axes, METRICS, strict=True):
        for source in SOURCES:
            rs = [s for s in summary if s["source"] == source and not s["variant"]
                  and s[k] is not None]
            n = [s["agents"] for s in rs]
            (ln,) = ax.plot(n, [s[k] for s in rs], "o-", label=source)
            ax.fill_between(n, [s[k + "_min"] for s in rs], [s[k + "_max"] for s in rs],
                            color=ln.get_color(), alpha=0.15)
            if k == "mre_m":
                ax.plot(n, [s["per_agent_mre_m"] for s in rs], ":", color=ln.get_color(),
                        label=f"{source}: per-agent median")
        ax.axhline(PAPER_1[k], color="k", lw=1, ls="--", label="paper, 1 agent")
        ax.set_xscale("log")
        ax.set_xticks(list(SIZES), [str(s) for s in SIZES])
        ax.set_xlabel("agents")
        ax.set_title(f"HEB Fencing {titles[k]}, circle 30 m")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("median over seeds (band: min-max); paper profile with Doppler on "
                 "(0.05 m/s noise, 0.01 m/s resolution)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110, metadata={"Software": "hsurf"})
    plt.close(fig)


def _fmt(v: float | None, d: int = 3) -> str:
    return "-" if v is None else f"{v:.{d}g}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="docs/figures/scaling")
    ap.add_argument("--seeds", type=int, default=5, help="seeds per cell up to 20 agents")
    ap.add_argument("--seeds-large", type=int, default=2, help="seeds per cell at 50 agents")
    ap.add_argument("--seeds-127", type=int, default=1, help="seeds per cell at 127 agents")
    ap.add_argument("--sizes", default=",".join(map(str, SIZES)))
    ap.add_argument("--duration", type=float, default=1000.0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--no-ablation", action="store_true")
    a = ap.parse_args()
    sizes = [int(s) for s in a.sizes.split(",")]
    jobs: list[tuple[int, str, int, float, dict[str, Any]]] = []
    for n in sizes:
        seeds = a.seeds_127 if n > 50 else a.seeds_large if n >= 50 else a.seeds
        for source in SOURCES:
            jobs += [(n, source, s, a.duration, {}) for s in range(1, seeds + 1)]
    if not a.no_ablation and 10 in sizes:
        jobs += [(10, "doppler", s, a.duration, {"controller.carry_range": False})
                 for s in range(1, a.seeds + 1)]
    jobs.sort(key=lambda j: -j[0])  # the longest first, for the two workers
    t0 = time.perf_counter()
    rows = []
    with ProcessPoolExecutor(max_workers=a.jobs) as ex:
        futs = [ex.submit(run_one, j) for j in jobs]
        for i, f in enumerate(as_completed(futs), 1):
            rows.append(f.result())
            print(f"\r{i}/{len(jobs)} runs, {time.perf_counter() - t0:.0f} s", end="", flush=True)
    print()
    summary = summarise(rows)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "scaling.json").write_text(json.dumps(
        {"study_wall_s": time.perf_counter() - t0, "summary": summary, "runs": rows},
        indent=1) + "\n")
    plot(summary, out / "scaling.png")
    print(f"study wall time {time.perf_counter() - t0:.0f} s with {a.jobs} workers")
    print("| agents | range rate | seeds | MRE (m) | MPE (m) | ART (s) | per-agent MRE (m) | "
          "failsafe entries / time (s), all seeds | learned timeout (s) | wall per run (s) | "
          "bus messages per run |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for s in summary:
        src = s["source"] + (f" ({s['variant']})" if s["variant"] else "")
        cells = [f"{_fmt(s[k])} ({_fmt(s[k + '_min'])}-{_fmt(s[k + '_max'])})" for k in METRICS]
        print(f"| {s['agents']} | {src} | {s['seeds']} | {' | '.join(cells)} | "
              f"{_fmt(s['per_agent_mre_m'])} | {s['failsafe_entries']} / "
              f"{s['failsafe_time_s']:.0f} | {s['failsafe_timeout_s']:.0f} | {s['wall_s']:.1f} | "
              f"{s['bus_messages']:.0f} |")


if __name__ == "__main__":
    main()
