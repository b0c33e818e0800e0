"""RVB Fencing: the paper's Alg. 1 as written loses an agent; the default turn-back rule does not.

Same scenario, same seed, both rules: 2 agents, circle 25 m, 800 s, the ``paper`` profile,
0 % loss (seed 7, the worst escape of seeds 1-8 on Alg. 1). Writes
``OUT/rvb-escape.png`` (tracks and range error e = r - R of both rules) and ``OUT/rvb-escape.json``
(per agent: worst excursion, longest time outside, share of time outside, unfinished ones
included). Usage: ``python benchmarks/rvb_escape.py [--out docs/figures/robustness] [--seed 7]``
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np


def run(rule: str, seed: int, loss: float = 0.0) -> tuple[dict[str, Any], Any]:
    from common.config import load
    from hsurf.simulation import run_scenario

    cfg = load(None, {"behaviour": "rvb-fencing", "agents": 2, "shape": "circle:25",
                      "duration_s": 800.0, "seed": seed, "channel.loss_base": loss,
                      "controller.rvb_fencing": rule, "output.figure": False})
    res = run_scenario(cfg)
    return res.metrics, res.swarm.recorder


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hsurf.simulation import paired_by_time

    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="docs/figures/robustness")
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(2, 2, figsize=(11, 8.5))
    summary: dict[str, Any] = {"seed": a.seed}
    for col, rule in enumerate(("paper", "turn-back")):
        met, rec = run(rule, a.seed)
        summary[rule] = {n: {k: round(v, 2) for k, v in m.items()
                             if k in ("worst_excursion_m", "longest_outside_s",
                                      "time_outside_frac")}
                         for n, m in met["per_agent"].items()}
        ax, ae = axes[0][col], axes[1][col]
        ring = np.linspace(0, 2 * np.pi, 361)
        ax.plot(25 * np.sin(ring), 25 * np.cos(ring), "k--", lw=1, label="fence 25 m")
        fl = rec.arrays("floater")
        for node in ("agent1", "agent2"):
            t, x, y, fx, fy = paired_by_time(rec.arrays(node), fl)
            ax.plot(y - fy, x - fx, lw=0.8, label=node)
            ae.plot(t, np.hypot(x - fx, y - fy) - 25.0, lw=0.8, label=node)
        ax.set_aspect("equal")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        worst = max(v["worst_excursion_m"] for v in summary[rule].values())
        longest = max(v["longest_outside_s"] for v in summary[rule].values())
        title = "Alg. 1 as written (rvb-fencing-paper)" if rule == "paper" else (
            "turn-back (default rvb-fencing)")
        ax.set_title(f"{title}\nworst {worst:.1f} m out, longest {longest:.0f} s outside",
                     fontsize=9)
        ax.legend(fontsize=7)
        ae.axhline(0, color="k", lw=0.8)
        ae.set_xlabel("t (s)")
        ae.set_ylabel("e = r - R (m)")
        ae.grid(alpha=0.3)
    fig.suptitle(f"RVB Fencing, 2 agents, circle 25 m, 800 s, paper profile, seed {a.seed}",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "rvb-escape.png", dpi=100, metadata={"Software": "hsurf"})
    (out / "rvb-escape.json").write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    print(json.dumps(summary, indent=1, sort_keys=True))


if __name__ == "__main__":
    main()
