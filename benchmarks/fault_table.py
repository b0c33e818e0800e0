"""The scenario rows of docs/reliability.md's fault table: the paper's scenario with one fault.

Each row is ``hsurf.simulation.run_scenario`` under virtual time (3 agents, HEB Fencing, circle
30 m, ``paper`` profile, 1000 s, seed 1) with one ``[[faults]]`` table; it prints MRE, dips,
range updates per agent, the fault counters and every agent's failsafe entries and exits.

    python benchmarks/fault_table.py
"""

from __future__ import annotations

import statistics
from typing import Any

from common.config import load
from hsurf.simulation import run_scenario

ROWS: dict[str, list[dict[str, Any]]] = {
    "none": [],
    "blackout 300-360 s": [{"kind": "blackout", "start_s": 300.0, "end_s": 360.0}],
    "loss 50 % 300-500 s": [{"kind": "loss", "p": 0.5, "start_s": 300.0, "end_s": 500.0}],
    "outliers +20 m p 0.2 300-600 s": [{"kind": "outlier", "p": 0.2, "offset_m": 20.0,
                                         "start_s": 300.0, "end_s": 600.0}],
    "agent2 modem mute 300-400 s": [{"kind": "mute", "nodes": ["agent2"], "start_s": 300.0,
                                     "end_s": 400.0}],
    "agent1 clock +20 s 300-600 s": [{"kind": "clock_jump", "nodes": ["agent1"],
                                      "jump_s": 20.0, "start_s": 300.0, "end_s": 600.0}],
    "floater clock -5 s 300-600 s": [{"kind": "clock_jump", "nodes": ["floater"],
                                      "jump_s": -5.0, "start_s": 300.0, "end_s": 600.0}],
}


def main() -> None:
    for name, faults in ROWS.items():
        res = run_scenario(load(None, {"agents": 3, "duration_s": 1000, "output.figure": False,
                                       "faults": faults}))
        c = res.metrics["counters"]
        run = res.metrics["run"]
        logs = {a.node: [(round(t, 1), s) for t, s, _ in a.failsafe_log]
                for a in res.swarm.agents if a.failsafe_log}
        print(f"{name}: MRE {run['mre_m']:.2f} m, dips {run['dips']}, updates/agent "
              f"{statistics.mean(c['range_updates_per_agent'].values()):.0f}, faults "
              f"{c['faults']}, errors {sum(sum(v.values()) for v in c['errors'].values())}, "
              f"failsafe {logs}", flush=True)


if __name__ == "__main__":
    main()
