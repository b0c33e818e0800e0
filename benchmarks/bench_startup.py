"""Start-up of ``hsurf sim`` on lockstep: from the launch to every node's first grant.

Runs the whole command (``python -m hsurf.cli sim``, a fresh interpreter, as a user types it)
``--repeats`` times for each tree given (``--trees new[,BASE]``: a source tree on PYTHONPATH;
``new`` is this one), interleaved so that both see the same load, with a short scenario
(HEB Milling, ``--agents`` agents, ``--duration`` simulated seconds) and reports medians of:

* ``ready_s``: from spawning the router to the master's t = 0 grant, every node joined
  (``distributed.json``; absent in trees before it was recorded);
* ``startup_s``: from spawning the router to every node's liveliness token;
* ``command_s``: the whole command, interpreter start to exit (a 1 s run adds little);
* per node (``HSURF_LOCKSTEP_STATS=1``, this tree only): wall seconds from the process's
  creation to the end of its imports, its Zenoh session, its services and its first grant,
  and its CPU seconds by then.

Bytecode is compiled first for every tree (``compileall``), as an installed package has it.

    python benchmarks/bench_startup.py --agents 10 --repeats 5
    python benchmarks/bench_startup.py --agents 10 --repeats 5 --trees new,/tmp/base
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent.parent
PHASE = re.compile(r"lockstep: (\S+): start-up (.*) \(CPU ([0-9.]+) s\)")


def run_once(tree: Path, agents: int, duration: float) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as d:
        env = {**os.environ, "PYTHONPATH": str(tree), "HSURF_LOCKSTEP_STATS": "1"}
        env.pop("HSURF_CLOCK", None)
        t0 = time.monotonic()
        subprocess.run([sys.executable, "-m", "hsurf.cli", "sim", "--behaviour", "heb-milling",
                        "--agents", str(agents), "--duration", f"{duration:g}", "--out", d,
                        "-q", "--set", "output.figure=false"], env=env, cwd=tree, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=600)
        command_s = time.monotonic() - t0
        dist = json.loads((Path(d) / "distributed.json").read_text())
        nodes: dict[str, dict[str, float]] = {}
        for log in (Path(d) / "logs").glob("*.log"):
            for line in log.read_text(errors="replace").splitlines():
                mt = PHASE.search(line)
                if mt:
                    # "imports 2.882 s, session 3.323 s, ..., first grant 3.875 s"
                    parts = [p.rsplit(" ", 2) for p in mt.group(2).split(", ")]
                    ph = {name: float(value) for name, value, _unit in parts}
                    ph["cpu"] = float(mt.group(3))
                    nodes[mt.group(1)] = ph
    return {"ready_s": dist.get("ready_s"), "startup_s": dist.get("startup_s"),
            "command_s": command_s, "nodes": nodes}


def med(xs: list[float | None]) -> float | None:
    v = [x for x in xs if x is not None]
    return round(statistics.median(v), 3) if v else None


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--agents", type=int, default=10)
    ap.add_argument("--duration", type=float, default=1.0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--trees", default="new", help="comma-separated: new and/or source trees")
    a = ap.parse_args()
    trees = {t: (HERE if t == "new" else Path(t).resolve()) for t in a.trees.split(",")}
    for tree in trees.values():
        subprocess.run([sys.executable, "-m", "compileall", "-q", "common", "hsurf", "agent",
                        "floater", "acoustic_channel_emulator"], cwd=tree, check=True,
                       stdout=subprocess.DEVNULL)
    runs: dict[str, list[dict[str, Any]]] = {t: [] for t in trees}
    loads = []
    for _ in range(a.repeats):
        for name, tree in trees.items():
            r = run_once(tree, a.agents, a.duration)
            r["load"] = os.getloadavg()[0]
            loads.append(r["load"])
            runs[name].append(r)
            print(json.dumps({"tree": name, **{k: v for k, v in r.items() if k != "nodes"}}),
                  flush=True)
    print(f"\n{a.agents} agents, {a.repeats} runs per tree, medians (min-max); 1-minute load "
          f"average {min(loads):.1f}-{max(loads):.1f}\n")
    print("| tree | ready: first grant (s) | every token (s) | whole command (s) |")
    print("|---|---|---|---|")
    for name, rs in runs.items():
        cells = []
        for k in ("ready_s", "startup_s", "command_s"):
            v = [r[k] for r in rs if r[k] is not None]
            cells.append(f"{med(v)} ({min(v):.2f}-{max(v):.2f})" if v else "-")
        print(f"| {name} | " + " | ".join(cells) + " |")
    for name, rs in runs.items():
        per = [n for r in rs for n in r["nodes"].values()]
        if not per:
            continue
        print(f"\n{name}: per node, median over every node of every run: wall s from the "
              "process's creation to the end of each phase; CPU s by the first grant")
        keys = [k for k in per[0] if k != "cpu"]
        print("| " + " | ".join(keys) + " | CPU |")
        print("|" + "---|" * (len(keys) + 1))
        print("| " + " | ".join(str(med([p.get(k) for p in per])) for k in keys)
              + f" | {med([p['cpu'] for p in per])} |")


if __name__ == "__main__":
    main()
