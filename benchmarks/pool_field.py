"""The ``pool`` and ``field`` profiles against the paper's pool and field rows (Tables 6 and 7).

Every row is run with several seeds (initial positions and headings, channel noise and loss);
the median of each metric is reported with its min-max. The first seed of each row keeps its
run folder (``RUNS/<row>/``) and its figure is copied to ``OUT/<row>.png``; the results go to
``OUT/results.json``. What each row sets, and why, is in
``docs/pool-field.md``:

* all pool and field fencing rows keep the last heading inside the boundary
  (``controller.inside = "keep-heading"``, section 3.3.1), with HEB Fencing (Alg. 3);
* milling rows are RVB Milling (Alg. 2) with k = 20 deg/m and k_rate = 2 deg/s (section 3.4);
* the field rows add a small wave (``vehicle.wave_*``) and a weak current (section 4.1:
  "weak underwater currents and small waves"), both our assumptions;
* ``--variant`` adds rows with other range-rate sources (``doppler``, ``fused``) for the HEB
  Fencing rows.

Usage: ``python benchmarks/pool_field.py [--seeds 5] [--duration 600] [--jobs 2]
[--out docs/figures/pool-field] [--runs out/pool-field]``
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

FENCING = ("mre_m", "mpe_m", "art_s")
MILLING = ("mre_m", "sigma_m", "mu_m")

POOL_FENCING = {"behaviour": "heb-fencing", "profile": "pool",
                "controller.inside": "keep-heading"}
POOL_MILLING = {"behaviour": "rvb-milling", "profile": "pool", "controller.k_deg_per_m": 20,
                "controller.k_rate_deg_s": 2}
# Section 4.1: "weak underwater currents and small waves" -- our figures: 2 cm/s current across
# the bay, a wave of about 10 cm amplitude and 3 s period (0.13 m/s orbital velocity at 1 m).
FIELD_SEA = {"profile": "field", "vehicle.current_y_mps": 0.02, "vehicle.wave_velocity_mps": 0.13,
             "vehicle.wave_period_s": 3.0, "vehicle.wave_direction_deg": 45.0}


@dataclass(frozen=True)
class Row:
    id: str
    table: str
    title: str
    paper: dict[str, float]
    overrides: dict[str, Any] = field(default_factory=dict)


ROWS: tuple[Row, ...] = (
    Row("pool-fencing-1", "Table 6", "Pool, HEB Fencing, 1 agent, circle 2 m, f_x 0.5 N",
        {"mre_m": 1.891, "mpe_m": 1.135, "art_s": 30.910},
        {**POOL_FENCING, "agents": 1, "shape": "circle:2", "controller.surge_n": 0.5}),
    Row("pool-fencing-2", "Table 6", "Pool, HEB Fencing, 2 agents, circle 2 m, f_x 0.5 N",
        {"mre_m": 3.484, "mpe_m": 2.393, "art_s": 39.833},
        {**POOL_FENCING, "agents": 2, "shape": "circle:2", "controller.surge_n": 0.5}),
    Row("pool-fencing-3", "Table 6", "Pool, HEB Fencing, 3 agents, circle 1.5 m, f_x 0.3 N",
        {"mre_m": 4.031, "mpe_m": 3.537, "art_s": 56.399},
        {**POOL_FENCING, "agents": 3, "shape": "circle:1.5", "controller.surge_n": 0.3}),
    Row("pool-fencing-current", "Table 6",
        "Pool, HEB Fencing, 1 agent, circle 1.5 m, f_x 1 N, current 0.08 m/s",
        {"mre_m": 2.933, "mpe_m": 2.037, "art_s": 21.482},
        {**POOL_FENCING, "agents": 1, "shape": "circle:1.5", "controller.surge_n": 1.0,
         "vehicle.current_y_mps": 0.08}),
    Row("field-fencing-1", "Table 6", "Field, HEB Fencing, 1 agent, circle 2 m, f_x 1 N",
        {"mre_m": 7.328, "mpe_m": 5.721, "art_s": 57.165},
        {**POOL_FENCING, **FIELD_SEA, "agents": 1, "shape": "circle:2",
         "controller.surge_n": 1.0}),
    Row("pool-milling-1", "Table 7", "Pool, RVB Milling, 1 agent, circle 2 m, f_x 0.5 N",
        {"mre_m": 2.498, "sigma_m": 0.598, "mu_m": 1.021},
        {**POOL_MILLING, "agents": 1, "shape": "circle:2", "controller.surge_n": 0.5}),
    Row("pool-milling-2", "Table 7", "Pool, RVB Milling, 2 agents, circle 2 m, f_x 0.5 N",
        {"mre_m": 2.734, "sigma_m": 0.484, "mu_m": 1.258},
        {**POOL_MILLING, "agents": 2, "shape": "circle:2", "controller.surge_n": 0.5}),
    Row("pool-milling-3", "Table 7", "Pool, RVB Milling, 3 agents, circle 1.5 m, f_x 0.3 N",
        {"mre_m": 3.469, "sigma_m": 0.617, "mu_m": 1.314},
        {**POOL_MILLING, "agents": 3, "shape": "circle:1.5", "controller.surge_n": 0.3}),
    Row("field-milling-1", "Table 7", "Field, RVB Milling, 1 agent, circle 2 m, f_x 1 N",
        {"mre_m": 2.551, "sigma_m": 0.717, "mu_m": 0.883},
        {**POOL_MILLING, **FIELD_SEA, "agents": 1, "shape": "circle:2",
         "controller.surge_n": 1.0}),
)


def _variants(rows: tuple[Row, ...], sources: list[str]) -> list[Row]:
    out = list(rows)
    for src in sources:
        for r in rows:
            if r.overrides.get("behaviour") == "heb-fencing":
                out.append(Row(f"{r.id}-{src}", r.table, f"{r.title}, {src} range rate", r.paper,
                               {**r.overrides, "range_rate": src}))
    return out


def run_one(job: tuple[Row, int, float, str, str, dict[str, Any]]) -> dict[str, Any]:
    import shutil

    from common.config import load
    from hsurf.simulation import run_scenario

    row, seed, duration, out, runs, extra = job
    over = {"duration_s": duration, "seed": seed, "initial.radius_m": 1.0, **row.overrides,
            **extra}
    cfg = load(None, over)
    folder = Path(runs) / row.id if seed == 1 else None
    res = run_scenario(cfg, folder, figure=seed == 1)
    if "range_rate" in row.overrides:  # the variants keep their run folder, not a docs figure
        folder = None
    if folder is not None:
        Path(out).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(folder / "figure.png", Path(out) / f"{row.id}.png")
    met = res.metrics
    c = met["counters"]
    upd = sum(c["range_updates_per_agent"].values()) / cfg.agents / duration
    return {"row": row.id, "seed": seed, "run": met["run"], "range_update_hz": upd,
            "ping_timeouts": c["ping_timeouts"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default="docs/figures/pool-field")
    ap.add_argument("--runs", default="out/pool-field")
    ap.add_argument("--variant", default="doppler,fused",
                    help="extra range-rate sources for the HEB Fencing rows ('' for none)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="an override for every row, e.g. vehicle.mass_kg=10")
    a = ap.parse_args()
    from hsurf.cli import _value

    extra = {k: _value(v) for k, v in (s.split("=", 1) for s in a.set)}
    rows = _variants(ROWS, [s for s in a.variant.split(",") if s])
    jobs = [(r, s, a.duration, a.out, a.runs, extra) for r in rows
            for s in range(1, a.seeds + 1)]
    t0 = time.perf_counter()
    results: dict[str, list[dict[str, Any]]] = {}
    with ProcessPoolExecutor(max_workers=a.jobs) as ex:
        futs = [ex.submit(run_one, j) for j in jobs]
        for i, f in enumerate(as_completed(futs), 1):
            r = f.result()
            results.setdefault(r["row"], []).append(r)
            print(f"\r{i}/{len(jobs)} runs, {time.perf_counter() - t0:.0f} s", end="", flush=True)
    print()
    table = []
    print(f"{a.seeds} seeds per row, {a.duration:g} s each, median (min-max); "
          f"wall {time.perf_counter() - t0:.0f} s")
    print("| row | metric | paper | ours (median) | ours (min-max) | range updates (Hz) |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        rs = sorted(results[row.id], key=lambda r: r["seed"])
        keys = FENCING if "fencing" in row.id else MILLING
        ok = [r for r in rs if r["run"].get("dips", 1) or "fencing" not in row.id]
        entry: dict[str, Any] = {"id": row.id, "title": row.title, "paper": row.paper,
                                 "overrides": row.overrides, "ours": {}, "runs": rs}
        hz = statistics.median(r["range_update_hz"] for r in rs)
        for k in keys:
            vals = [r["run"][k] for r in ok if r["run"].get(k) is not None]
            med = statistics.median(vals) if vals else None
            entry["ours"][k] = {"median": med, "min": min(vals, default=None),
                                "max": max(vals, default=None)}
            ms = "-" if med is None else f"{med:.3g}"
            rng = "-" if not vals else f"{min(vals):.3g}-{max(vals):.3g}"
            print(f"| {row.title} | {k} | {row.paper[k]:.4g} | {ms} | {rng} | {hz:.3f} |")
        entry["range_update_hz"] = hz
        table.append(entry)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(
        {"seeds": a.seeds, "duration_s": a.duration, "extra": extra, "rows": table},
        indent=1) + "\n")


if __name__ == "__main__":
    main()
