"""``hsurf run``'s critical path on two free cores, in CPU seconds: what the figure process
(hsurf/figure_process.py) takes off the command's wall time, measured on a loaded machine.

The wall time of a command on a shared machine is mostly waiting for a core; CPU time is not.
With the figure drawn by a forked process, each process has a core of its own on two free
cores, so CPU seconds are wall seconds on each: the child is ready (matplotlib imported, axes
laid out) at the fork plus its CPU so far, draws once it is ready and has the data, and the
command ends when the parent has done its own work and the drawing is done. Without a figure
process (BASE before 484bb07) the critical path is all the CPU time. Each tree in turn,
interleaved, ``--repeats`` times; medians (min-max). Run from a tree with FigureProcess:

    python benchmarks/figure_overlap.py --base /tmp/hsurf-base --repeats 5
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]

# Run in a fresh interpreter with PYTHONPATH at the tree: the whole ``hsurf run`` command, with
# the hand-over and the child's drawing timed when the tree has a figure process.
PROBE = r"""
import json, os, resource, sys, time, contextlib, io
import hsurf.cli
out = sys.argv[1]
rec = {}
try:
    import hsurf.figure_process as FP
except ImportError:
    FP = None
if FP is not None:
    child0, draw0, wait0 = FP._child, FP.FigureProcess.draw, FP.FigureProcess.wait
    start0 = FP.FigureProcess.start.__func__
    def child(cfg, jobs, results):
        import hsurf.figures as F
        real = F.draw_figure
        def timed(*a, **k):
            c = time.process_time()  # the child's CPU so far: its imports and the layout
            real(*a, **k)
            with open(out + ".draw", "w") as f:
                f.write(json.dumps([c, time.process_time() - c]))
        F.draw_figure = timed
        child0(cfg, jobs, results)
    def start(cls, cfg):
        fp = start0(cls, cfg)
        rec["fork"] = time.process_time()
        return fp
    FP.FigureProcess.start = classmethod(start)
    def draw(self, *a, **k):
        draw0(self, *a, **k)
        rec["handover"] = time.process_time()
    def wait(self):
        rec["wait"] = time.process_time()
        wait0(self)
    FP._child, FP.FigureProcess.draw, FP.FigureProcess.wait = child, draw, wait
with contextlib.redirect_stdout(io.StringIO()):
    assert hsurf.cli.main(["run", "--out", out, *sys.argv[2:]]) == 0
me = resource.getrusage(resource.RUSAGE_SELF)
ch = resource.getrusage(resource.RUSAGE_CHILDREN)
own, kids = me.ru_utime + me.ru_stime, ch.ru_utime + ch.ru_stime
critical = own if "handover" in rec else own + kids
if "handover" in rec:
    # On two free cores each process has its own: CPU seconds are wall seconds on each, the
    # child's from the fork. It draws once it is ready and has the data, the parent waits.
    prep, drawing = json.loads(open(out + ".draw").read())
    end = max(rec["handover"], rec["fork"] + prep) + drawing
    critical += max(0.0, end - rec["wait"])
print(json.dumps({"critical": critical, "cpu": own + kids}))
"""


def run_once(tree: Path, out: Path, cache: Path, args: list[str]) -> dict[str, float]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env.update(PYTHONPATH=str(tree), PYTHONPYCACHEPREFIX=str(cache))
    p = subprocess.run([sys.executable, "-c", PROBE, str(out), *args], env=env, check=True,
                       capture_output=True, text=True, cwd=tree)
    return json.loads(p.stdout.strip().splitlines()[-1])


def _fmt(xs: list[float]) -> str:
    return f"{statistics.median(xs):.2f} ({min(xs):.2f}-{max(xs):.2f})"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--base", required=True, type=Path)
    ap.add_argument("--new", type=Path, default=HERE)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("args", nargs="*", help="more arguments of hsurf run (default: none, the "
                                            "3 agents x 1000 s of the issue, with the figure)")
    a = ap.parse_args()
    trees = {"base": a.base.resolve(), "new": a.new.resolve()}
    res: dict[str, list[dict[str, float]]] = {"base": [], "new": []}
    load = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for label, tree in trees.items():  # warm-up: bytecode compiled
            run_once(tree, tmp / f"warm-{label}", tmp / f"pyc-{label}", ["--duration", "10"])
        for rep in range(a.repeats):
            for label in (("base", "new") if rep % 2 == 0 else ("new", "base")):
                res[label].append(run_once(trees[label], tmp / f"{label}-{rep}",
                                           tmp / f"pyc-{label}", a.args))
                load.append(os.getloadavg()[0])
    print(f"# {a.repeats} interleaved repeats; load average {min(load):.1f}-{max(load):.1f}")
    print("| tree | critical path on 2 free cores (CPU-s) | CPU, all processes (s) |")
    print("|---|---|---|")
    for label in trees:
        print(f"| {label} | {_fmt([r['critical'] for r in res[label]])} | "
              f"{_fmt([r['cpu'] for r in res[label]])} |")
    cb = statistics.median(r["critical"] for r in res["base"])
    cn = statistics.median(r["critical"] for r in res["new"])
    print(f"critical path ratio (base / new): {cb / cn:.2f}x")
    print(json.dumps({"trees": {k: str(v) for k, v in trees.items()}, "results": res}))


if __name__ == "__main__":
    main()
