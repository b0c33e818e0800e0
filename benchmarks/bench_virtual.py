"""Whole ``hsurf`` commands under virtual time, this tree against another one, side by side.

Each case is a complete command line (interpreter start, imports, the run, the files, the figure
when the command draws one), run as a subprocess with ``PYTHONPATH`` set to each tree in turn,
interleaved ``--repeats`` times so that the load of a shared machine spreads over both; reported
are the median wall and CPU times (the child's user + system), their min-max, the ratio of the
medians (base / new) and the issue's target. Bytecode is cached outside the trees
(``PYTHONPYCACHEPREFIX``), as for an installed package, after one untimed warm-up per tree.

    git worktree add /tmp/hsurf-base <commit before the speed-up>
    python benchmarks/bench_virtual.py --base /tmp/hsurf-base --repeats 3
    python benchmarks/bench_virtual.py --base /tmp/hsurf-base --cases reproduce --repeats 1

``--order lockstep`` gives the ``run`` cases ``--order lockstep``: against a tree from before the
default became lockstep (25461cc), so that both trees run the same order.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]

# name -> (arguments of hsurf, target wall time in s on 2 cores, what)
CASES: dict[str, tuple[list[str], float | None, str]] = {
    "run3": (["run"], 1.0, "hsurf run, 3 agents x 1000 s, with its figure"),
    "run3-nofig": (["run", "--set", "output.figure=false"], 1.0,
                   "hsurf run, 3 agents x 1000 s, no figure"),
    "run10": (["run", "--agents", "10", "--set", "output.figure=false"], None,
              "hsurf run, 10 agents x 1000 s, no figure"),
    "run30": (["run", "--agents", "30", "--set", "output.figure=false"], None,
              "hsurf run, 30 agents x 1000 s, no figure"),
    "run100": (["run", "--agents", "100", "--set", "output.figure=false"], 15.0,
               "hsurf run, 100 agents x 1000 s, no figure"),
    "reproduce": (["reproduce", "paper", "--seeds", "9", "--jobs", "2"], 60.0,
                  "hsurf reproduce paper, its rows x 9 seeds, 2 workers"),
}


def run_once(tree: Path, args: list[str], out: Path, cache: Path) -> tuple[float, float]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env.update(PYTHONPATH=str(tree), PYTHONPYCACHEPREFIX=str(cache))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "hsurf.cli", *args, "--out", str(out)], env=env,
                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tree)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def _fmt(xs: list[float]) -> str:
    return f"{statistics.median(xs):.2f} ({min(xs):.2f}-{max(xs):.2f})"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--base", required=True, type=Path, help="the tree to compare against")
    ap.add_argument("--new", type=Path, default=HERE, help="default: this tree")
    ap.add_argument("--cases", default="run3,run3-nofig,run100",
                    help=f"comma-separated, of {', '.join(CASES)}")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--keep", type=Path, help="copy every run's output folder here")
    ap.add_argument("--order", choices=("asyncio", "lockstep"),
                    help="give the run cases this --order (both trees must have it; default: "
                         "each tree's own default; since 25461cc that is lockstep)")
    a = ap.parse_args()
    names = a.cases.split(",")
    cases = {n: ([*args, "--order", a.order] if a.order and args[0] == "run" else args, *rest)
             for n, (args, *rest) in CASES.items()}
    trees = {"base": a.base.resolve(), "new": a.new.resolve()}
    res: dict[str, dict[str, list[tuple[float, float]]]] = {n: {"base": [], "new": []}
                                                             for n in names}
    load = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for label, tree in trees.items():  # warm-up: bytecode compiled, nothing timed
            run_once(tree, ["run", "--duration", "10"], tmp / f"warm-{label}",
                     tmp / f"pyc-{label}")
        for rep in range(a.repeats):
            for n in names:
                order = ("base", "new") if rep % 2 == 0 else ("new", "base")
                for label in order:
                    out = tmp / f"{n}-{label}-{rep}"
                    res[n][label].append(run_once(trees[label], cases[n][0], out,
                                                  tmp / f"pyc-{label}"))
                    load.append(os.getloadavg()[0])
                    if a.keep is not None:
                        shutil.copytree(out, a.keep / out.name, dirs_exist_ok=True)
    print(f"# {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
          f"{a.repeats} interleaved repeats; load average {min(load):.1f}-{max(load):.1f}; "
          f"order {a.order or 'each tree default'}")
    print("| case | target | wall base (s) | wall new (s) | wall ratio | CPU base (s) "
          "| CPU new (s) | CPU ratio |")
    print("|---|---|---|---|---|---|---|---|")
    for n in names:
        b, w = res[n]["base"], res[n]["new"]
        wb, wn = [x[0] for x in b], [x[0] for x in w]
        cb, cn = [x[1] for x in b], [x[1] for x in w]
        target = CASES[n][1]
        goal = f"<= {target:g} s" if target else "-"
        print(f"| {CASES[n][2]} | {goal} | {_fmt(wb)} | "
              f"{_fmt(wn)} | {statistics.median(wb) / statistics.median(wn):.2f}x | "
              f"{_fmt(cb)} | {_fmt(cn)} | "
              f"{statistics.median(cb) / statistics.median(cn):.2f}x |")
    print(json.dumps({"trees": {k: str(v) for k, v in trees.items()}, "results": res}))


if __name__ == "__main__":
    main()
