"""A sweep's tables and figures, built from its run folders only.

``results.csv`` is tidy: one row per run and agent and one per run (``node`` = ``run``); a column
``run`` (the run's id), one per varied field under its ``--set`` name, ``seed``, ``node``, then
every metric under its ``metrics.json`` name (but one named like a column before it).
``summary.csv`` has one row per point of the sweep and metric (the ``run`` rows): the number of
seeds, the median, the quartiles, min and max.
Everything is computed from the files in ``runs/``, in the sweep's order, so a resumed sweep, or
one run elsewhere, writes the same bytes.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
import statistics
from pathlib import Path
from typing import Any

from hsurf.sweep.spec import Run

META_COLUMNS = ("run", "seed", "node")


def cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, int | str):
        return str(v)
    return json.dumps(v, sort_keys=True, separators=(",", ":"))


def _node_key(node: str) -> tuple[int, int, str]:
    if node == "run":
        return (0, 0, node)
    m = re.fullmatch(r"([a-z]+)(\d+)", node)
    return (1, int(m.group(2)), node) if m else (2, 0, node)


def metric_rows(metrics: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """``(node, metrics)`` of a run: the run's aggregate first, then each agent."""
    rows = [("run", metrics.get("run", {}))]
    per = metrics.get("per_agent", {})
    rows.extend((n, per[n]) for n in sorted(per, key=_node_key))
    return rows


def tidy_rows(runs: list[Run], fields: tuple[str, ...],
              metrics: dict[str, dict[str, Any]]) -> tuple[list[str], list[list[str]]]:
    names: set[str] = set()
    for rid in metrics:
        for _node, d in metric_rows(metrics[rid]):
            names.update(k for k, v in d.items() if _scalar(v))
    # A metric named like a column (``agents``, when the swarm size is an axis) is that column.
    cols = sorted(names - {*fields, *META_COLUMNS})
    header = ["run", *fields, "seed", "node", *cols]
    out: list[list[str]] = []
    for r in runs:
        mt = metrics.get(r.run_id)
        if mt is None:
            continue
        for node, d in metric_rows(mt):
            out.append([r.run_id, *(cell(r.point.get(f)) for f in fields), str(r.seed), node,
                        *(cell(d.get(c)) for c in cols)])
    return header, out


def _scalar(v: Any) -> bool:
    return v is None or isinstance(v, bool | int | float | str)


def write_csv(path: Path, header: list[str], rows: list[list[str]]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    from common.files import write_atomic

    write_atomic(path, buf.getvalue())  # a table is whole or absent


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def summary_rows(runs: list[Run], fields: tuple[str, ...],
                 metrics: dict[str, dict[str, Any]]) -> tuple[list[str], list[list[str]]]:
    """Median and spread across seeds of every run-level metric, per point."""
    points: dict[str, tuple[dict[str, Any], list[dict[str, Any]]]] = {}
    for r in runs:
        key = json.dumps([r.point.get(f) for f in fields], sort_keys=True)
        entry = points.setdefault(key, (r.point, []))
        if r.run_id in metrics:
            entry[1].append(metrics[r.run_id].get("run", {}))
    names = sorted({k for _p, ms in points.values() for d in ms for k, v in d.items()
                    if _num(v) is not None} - {*fields, *META_COLUMNS})
    header = [*fields, "metric", "seeds", "median", "q25", "q75", "min", "max"]
    out: list[list[str]] = []
    for point, ms in points.values():
        for k in names:
            vals = sorted(x for d in ms if (x := _num(d.get(k))) is not None)
            if not vals:
                continue
            q25, q75 = (statistics.quantiles(vals, n=4, method="inclusive")[::2]
                        if len(vals) > 1 else (vals[0], vals[0]))
            out.append([*(cell(point.get(f)) for f in fields), k, str(len(vals)),
                        cell(float(statistics.median(vals))), cell(float(q25)), cell(float(q75)),
                        cell(vals[0]), cell(vals[-1])])
    return header, out


# One plot, as data (picklable, for a worker): file name, axis, metric, whether the axis is
# numeric, every x label, the number of groups, and per group its label and its points
# (x, every seed's value).
PlotLine = tuple[str, list[tuple[float, list[float]]]]
PlotJob = tuple[str, str, str, bool, list[str], int, list[PlotLine]]


def plot_jobs(runs: list[Run], fields: tuple[str, ...],
              metrics: dict[str, dict[str, Any]]) -> list[PlotJob]:
    """Every plot of :func:`plot_all` as data: one per run-level metric and axis."""
    if not fields or not metrics:
        return []
    names = sorted({k for r in runs if r.run_id in metrics
                    for k, v in metrics[r.run_id].get("run", {}).items()
                    if _num(v) is not None and k not in (*fields, "agents")})
    jobs: list[PlotJob] = []
    for axis in fields:
        others = [f for f in fields if f != axis]
        xs_all = list(dict.fromkeys(cell(r.point.get(axis)) for r in runs))
        numeric = all(_num(r.point.get(axis)) is not None for r in runs)
        groups: dict[str, list[Run]] = {}
        for r in runs:
            if r.run_id in metrics:
                label = ", ".join(f"{f}={cell(r.point.get(f))}" for f in others)
                groups.setdefault(label, []).append(r)
        for name in names:
            lines: list[PlotLine] = []
            for label, rs in groups.items():
                per_x: dict[str, list[float]] = {}
                xval: dict[str, float] = {}
                for r in rs:
                    v = _num(metrics[r.run_id]["run"].get(name))
                    if v is None:
                        continue
                    xk = cell(r.point.get(axis))
                    per_x.setdefault(xk, []).append(v)
                    xn = _num(r.point.get(axis))
                    xval[xk] = xn if numeric and xn is not None else float(xs_all.index(xk))
                keys = sorted(per_x, key=lambda k: xval[k])
                if keys:
                    lines.append((label, [(xval[k], per_x[k]) for k in keys]))
            jobs.append((f"{name}__{axis}.png", axis, name, numeric, xs_all, len(groups), lines))
    return jobs


def draw_plot(job: PlotJob) -> tuple[str, bytes]:
    """One plot of :func:`plot_jobs` as PNG bytes: every seed as a dot, the median per point as
    a line, one line per combination of the other axes. Pure (no files): a sweep's workers draw
    them side by side."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fname, axis, name, numeric, xs_all, n_groups, lines = job
    fig = Figure(figsize=(6.4, 4.2))  # not pyplot: no figure manager, no GUI machinery
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for label, pts in lines:
        line = ax.plot([x for x, _ in pts], [statistics.median(vs) for _, vs in pts],
                       marker="o", label=label or None)[0]
        for x, vs in pts:
            ax.scatter([x] * len(vs), vs, s=10, alpha=0.35, color=line.get_color())
    if not numeric:
        ax.set_xticks(range(len(xs_all)), xs_all)
    ax.set_xlabel(axis)
    ax.set_ylabel(name)
    ax.set_title(f"{name} vs {axis} (median; dots: seeds)")
    ax.grid(alpha=0.3)
    if n_groups > 1:
        ax.legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, metadata={"Software": "hsurf"})
    return fname, buf.getvalue()


def plot_all(out: Path, runs: list[Run], fields: tuple[str, ...],
             metrics: dict[str, dict[str, Any]], backend: Any = None) -> list[Path]:
    """One PNG per run-level metric and axis in ``out/plots/`` (:func:`draw_plot`); drawn by
    the workers of ``backend`` (a :class:`hsurf.sweep.execute.LocalBackend` that is up), side
    by side, else here."""
    jobs = plot_jobs(runs, fields, metrics)
    if not jobs:
        return []
    d = out / "plots"
    d.mkdir(parents=True, exist_ok=True)
    drawn = dict(backend.map_unordered(draw_plot, jobs) if backend is not None
                 else map(draw_plot, jobs))
    written = []
    for job in jobs:
        p = d / job[0]
        p.write_bytes(drawn[job[0]])
        written.append(p)
    return written
