"""The runs and figures of ``docs/beyond-the-paper.md``: star-shaped shapes and a moving Floater.

Each run is one ``hsurf run`` (one seed, every service in one process under virtual time); its
folder (metrics.json, trajectory.csv, figure.png) goes to ``RUNS/<name>/`` and the figure is
copied to ``FIGURES/<name>.png``. Prints the metrics table of the page.
Usage: ``python benchmarks/beyond_figures.py [--runs out/beyond] [--figures docs/figures/beyond]``
"""

from __future__ import annotations

import argparse
import shutil
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

POLYGON = "polygon:30,0;10,25;-20,20;-25,-15;5,-30"
DOPPLER = {"range_rate": "doppler", "channel.doppler": True}

RUNS: dict[str, dict[str, Any]] = {
    "polygon-fencing-3": {"shape": POLYGON},
    "polygon-milling-3": {"shape": POLYGON, "behaviour": "heb-milling"},
    "ellipse-fencing-3": {"shape": "ellipse:40,20"},
    "ellipse-milling-3": {"shape": "ellipse:40,20", "behaviour": "heb-milling"},
    "ellipse-fencing-3-doppler": {"shape": "ellipse:40,20", **DOPPLER},
    "moving-floater-3": {"duration_s": 1200, "floater.velocity_mps": [0.08, 0.0]},
    "moving-floater-3-doppler": {"duration_s": 1200, "floater.velocity_mps": [0.08, 0.0],
                                 **DOPPLER},
    "moving-floater-3-current": {"duration_s": 1200, "floater.velocity_mps": [0.08, 0.0],
                                 "vehicle.current_y_mps": 0.05},
    "waypoints-floater-3": {"duration_s": 1200,
                            "floater.waypoints": [[600, 48, 0], [1200, 48, 48]]},
}


def run_one(item: tuple[str, dict[str, Any], str, str]) -> tuple[str, dict[str, Any]]:
    from common.config import load
    from hsurf.simulation import run_scenario

    name, over, runs, figures = item
    cfg = load(None, {"agents": 3, **over})
    res = run_scenario(cfg, Path(runs) / name)
    shutil.copyfile(Path(runs) / name / "figure.png", Path(figures) / f"{name}.png")
    return name, res.metrics["run"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", default="out/beyond")
    ap.add_argument("--figures", default="docs/figures/beyond")
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args()
    Path(a.figures).mkdir(parents=True, exist_ok=True)
    with ProcessPoolExecutor(max_workers=a.jobs) as ex:
        done = dict(ex.map(run_one, [(n, o, a.runs, a.figures) for n, o in RUNS.items()]))
    print("| run | metrics (run) |")
    print("|---|---|")
    for name, run in done.items():
        txt = ", ".join(f"{k} {v:.3g}" for k, v in run.items()
                        if isinstance(v, int | float) and not isinstance(v, bool))
        print(f"| {name} | {txt} |")


if __name__ == "__main__":
    main()
