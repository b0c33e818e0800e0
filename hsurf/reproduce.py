"""``hsurf reproduce paper``: every simulation row of the paper's Tables 6 and 7, side by side.

Each row is run with several seeds (initial positions and headings differ per seed); the median of
each metric is reported with its min-max range, because one 1000 s run holds only a handful of
dips and a single seed would make a noisy comparison. The rows are one sweep (hsurf/sweep): one
case per row times the seeds, resumable, on every core or on a Dask cluster; its tidy
``results.csv`` sits beside ``results.json``, and ``figures/<row>.png`` is each row's first seed.
"""

from __future__ import annotations

import json
import shutil
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hsurf.sweep import DaskBackend, LocalBackend, SweepSpec, run_sweep


@dataclass(frozen=True)
class Row:
    id: str
    table: str
    title: str
    behaviour: str
    shape: str
    agents: int
    paper: dict[str, float]
    overrides: dict[str, Any] = field(default_factory=dict)
    note: str = ""


FENCING = ("mre_m", "mpe_m", "art_s")
MILLING = ("mre_m", "sigma_m", "mu_m")

# The paper's HEB Fencing rows run Alg. 3 as printed: a range arrives, the agent acts. The
# default guard (dead reckoning between ranges, agent/controllers.py) is beyond the paper and has
# its own row.
_ALG3: dict[str, Any] = {"controller.fence_guard": False}

ROWS: tuple[Row, ...] = (
    Row("t6-heb-fencing-1", "Table 6", "HEB Fencing, circle 30 m, 1 agent", "heb-fencing",
        "circle:30", 1, {"mre_m": 1.458, "mpe_m": 0.698, "art_s": 8.437}, _ALG3,
        note="calibration row"),
    Row("t6-heb-fencing-2", "Table 6", "HEB Fencing, circle 30 m, 2 agents", "heb-fencing",
        "circle:30", 2, {"mre_m": 1.461, "mpe_m": 0.706, "art_s": 10.113}, _ALG3),
    Row("t6-heb-fencing-3", "Table 6", "HEB Fencing, circle 30 m, 3 agents", "heb-fencing",
        "circle:30", 3, {"mre_m": 1.905, "mpe_m": 0.778, "art_s": 13.531}, _ALG3),
    Row("t6-heb-fencing-3-guard", "Table 6", "HEB Fencing with the guard (the default), "
        "circle 30 m, 3 agents", "heb-fencing", "circle:30", 3,
        {"mre_m": 1.905, "mpe_m": 0.778, "art_s": 13.531},
        note="beyond the paper: docs/robustness.md"),
    Row("t6-heb-fencing-2-paper-sim", "Table 6", "HEB Fencing, circle 30 m, 2 agents, "
        "paper-sim delay", "heb-fencing", "circle:30", 2,
        {"mre_m": 1.461, "mpe_m": 0.706, "art_s": 10.113},
        {"scheduler.range_delay": "paper-sim", **_ALG3},
        note="range delayed N s as in the paper's sim"),
    Row("t6-heb-fencing-3-paper-sim", "Table 6", "HEB Fencing, circle 30 m, 3 agents, "
        "paper-sim delay", "heb-fencing", "circle:30", 3,
        {"mre_m": 1.905, "mpe_m": 0.778, "art_s": 13.531},
        {"scheduler.range_delay": "paper-sim", **_ALG3},
        note="range delayed N s as in the paper's sim"),
    Row("s241-rvb-fencing-3", "Sec. 2.4.1", "RVB Fencing (Alg. 1 as written), circle 30 m, "
        "3 agents", "rvb-fencing", "circle:30", 3, {"mre_m": 4.0, "art_s": 22.4},
        {"controller.rvb_fencing": "paper"}, note="paper: MRE about 4 m, ART 22.4 s"),
    Row("s241-rvb-fencing-3-turn-back", "Sec. 2.4.1", "RVB Fencing (turn-back, the default), "
        "circle 30 m, 3 agents", "rvb-fencing", "circle:30", 3, {"mre_m": 4.0, "art_s": 22.4},
        note="beyond the paper: docs/robustness.md"),
    Row("fig5-heb-fencing-square-3", "Fig. 5", "HEB Fencing, square 60 m, 3 agents",
        "heb-fencing", "square:60", 3, {}, _ALG3, note="figure only in the paper"),
    Row("fig5-heb-fencing-star-3", "Fig. 5", "HEB Fencing, star 30/10 m, 3 agents",
        "heb-fencing", "star:30,10", 3, {}, _ALG3, note="figure only in the paper"),
    Row("t7-heb-milling-1", "Table 7", "HEB Milling, circle 30 m, 1 agent", "heb-milling",
        "circle:30", 1, {"mre_m": 0.0, "sigma_m": 0.0177, "mu_m": -0.160}),
    Row("t7-heb-milling-2", "Table 7", "HEB Milling, circle 30 m, 2 agents", "heb-milling",
        "circle:30", 2, {"mre_m": 0.0, "sigma_m": 0.0397, "mu_m": -0.102}),
    Row("t7-heb-milling-3", "Table 7", "HEB Milling, circle 30 m, 3 agents", "heb-milling",
        "circle:30", 3, {"mre_m": 0.0879, "sigma_m": 0.0625, "mu_m": 0.00501}),
    Row("t7-rvb-milling-30-3", "Table 7", "RVB Milling, circle 30 m, 3 agents", "rvb-milling",
        "circle:30", 3, {"mre_m": 2.875, "sigma_m": 0.00976, "mu_m": 0.0970}),
    Row("t7-rvb-milling-2-3", "Table 7", "RVB Milling, circle 2 m, 3 agents", "rvb-milling",
        "circle:2", 3, {"mre_m": 3.321, "sigma_m": 0.133, "mu_m": 1.221}),
    Row("s242-heb-milling-square-3", "Sec. 2.4.2", "HEB Milling, square 60 m, 3 agents",
        "heb-milling", "square:60", 3, {"mre_m": 5.0}, note="paper: MRE about 5 m at corners"),
    Row("s242-heb-milling-star-3", "Sec. 2.4.2", "HEB Milling, star 30/10 m, 3 agents",
        "heb-milling", "star:30,10", 3, {"mre_m": 8.0}, note="paper: MRE about 8 m"),
)


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 100 else f"{v:.1f}"
    return str(v)


def paper_sweep(*, seeds: int = 5, duration_s: float = 1000.0,
                rows: tuple[Row, ...] = ROWS, order: str = "lockstep") -> SweepSpec:
    """The rows as a sweep: one case per row, ``seeds`` seeds each."""
    cases = tuple({"name": r.id, "behaviour": r.behaviour, "shape": r.shape, "agents": r.agents,
                   **r.overrides} for r in rows)
    return SweepSpec(base={"duration_s": duration_s}, cases=cases,
                     seeds=tuple(range(1, seeds + 1)), order=order)


def reproduce_paper(out: Path, *, seeds: int = 5, duration_s: float = 1000.0,
                    jobs: int | None = None, cluster: str | None = None,
                    rows: tuple[Row, ...] = ROWS, progress: bool = True,
                    order: str = "lockstep") -> list[dict[str, Any]]:
    """Run the rows as a sweep (resumable, on every core or a Dask cluster); write
    ``results.json`` and ``paper.md`` from its runs and each row's first-seed figure."""
    out.mkdir(parents=True, exist_ok=True)
    spec = paper_sweep(seeds=seeds, duration_s=duration_s, rows=rows, order=order)
    backend = DaskBackend(cluster) if cluster else LocalBackend(jobs)
    res = run_sweep(spec, out, backend=backend, figures=lambda r: r.seed == 1,
                    progress=progress, plots=False)
    if res.failed:
        raise RuntimeError(f"{len(res.failed)} runs failed (see {out}/failures.csv)")
    by_row: dict[str, list[Any]] = {}
    for run in res.runs:
        by_row.setdefault(run.point["name"], []).append(run)
    (out / "figures").mkdir(exist_ok=True)
    for r in rows:
        first = by_row[r.id][0]
        shutil.copyfile(out / "runs" / first.run_id / "figure.png",
                        out / "figures" / f"{r.id}.png")
    results = [[res.metrics[run.run_id]["run"] for run in by_row[r.id]] for r in rows]
    entries: list[dict[str, Any]] = []
    for i, r in enumerate(rows):
        runs = results[i]
        names = FENCING if r.behaviour.endswith("fencing") else MILLING
        ours: dict[str, Any] = {}
        spread: dict[str, Any] = {}
        # A fencing run without a single dip says nothing about MRE/MPE/ART (its zeros are not
        # errors): such seeds are left out of the medians and counted.
        counted = [x for x in runs if not r.behaviour.endswith("fencing") or x.get("dips")]
        for k in names:
            vals = [x[k] for x in counted if x.get(k) is not None]
            ours[k] = statistics.median(vals) if vals else None
            spread[k] = [min(vals), max(vals)] if vals else None
        if r.behaviour.endswith("fencing"):
            ours["dips"] = statistics.median(x["dips"] for x in runs)
            ours["seeds_without_dips"] = len(runs) - len(counted)
        entries.append({
            "id": r.id, "table": r.table, "title": r.title, "note": r.note,
            "what": {"behaviour": r.behaviour, "shape": r.shape, "agents": r.agents,
                     "profile": "paper", "duration_s": duration_s, "seeds": seeds,
                     **r.overrides},
            "paper": r.paper, "ours": ours, "ours_range": spread,
            "runs": [f"runs/{run.run_id}" for run in by_row[r.id]],
            "figure": f"figures/{r.id}.png",
        })
    from common.files import write_atomic

    write_atomic(out / "results.json", json.dumps(entries, indent=2) + "\n")
    write_atomic(out / "paper.md", paper_markdown(entries))
    return entries


def paper_markdown(entries: list[dict[str, Any]]) -> str:
    lines = ["| row | metric | paper | ours (median) | ours (min-max) | diff |",
             "|---|---|---|---|---|---|"]
    for e in entries:
        for k, v in e["ours"].items():
            if k in ("dips", "seeds_without_dips"):
                continue
            p = e["paper"].get(k)
            rng = e["ours_range"].get(k)
            diff = "-"
            if p is not None and v is not None and abs(p) > 1e-9:
                diff = f"{(v - p) / abs(p) * 100:+.0f}%"
            lines.append(f"| {e['title']} | {k} | {_fmt(p)} | {_fmt(v)} | "
                         f"{_fmt(rng[0]) + '-' + _fmt(rng[1]) if rng else '-'} | {diff} |")
    seeds = entries[0]["what"]["seeds"] if entries else 0
    return ("# Paper reproduction (generated by `hsurf reproduce paper`)\n\n"
            f"Profile `paper`, {seeds} seeds per row, median reported.\n\n"
            + "\n".join(lines) + "\n")
