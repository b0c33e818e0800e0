"""``hsurf sweep``: one base scenario, axes over any scenario field, many seeds (docs/sweeps.md).

* :mod:`hsurf.sweep.spec`: the sweep (axes, seeds, grid or random) expanded into validated runs;
* :mod:`hsurf.sweep.execute`: where runs run (local worker processes, a Dask cluster);
* :mod:`hsurf.sweep.results`: the tidy table, the summary and the figures.

The output folder holds one folder per run, ``runs/<id>/``, ``id`` a hash of the resolved
scenario and of the code version; a run whose folder is complete is not run again, so a sweep
that was stopped resumes where it was, and two sweeps that share runs share their results.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hsurf.sweep.execute import DaskBackend, Job, LocalBackend, execute_run
from hsurf.sweep.results import plot_all, summary_rows, tidy_rows, write_csv
from hsurf.sweep.spec import Run, SweepSpec, build_spec, code_version, cost, expand, scenario_dict

__all__ = ["DaskBackend", "LocalBackend", "Run", "SweepResult", "SweepSpec", "build_spec",
           "expand", "run_sweep"]


@dataclass
class SweepResult:
    runs: list[Run]
    metrics: dict[str, dict[str, Any]]  # run id -> metrics.json
    ran: list[str] = field(default_factory=list)  # ids run by this call
    reused: list[str] = field(default_factory=list)  # ids found complete in the output
    failed: dict[str, str] = field(default_factory=dict)  # id -> error
    out: Path | None = None

    def table(self) -> Path:
        assert self.out is not None
        return self.out / "results.csv"


def _complete(d: Path, figures: bool, trajectories: bool) -> bool:
    return ((d / "metrics.json").is_file() and (not figures or (d / "figure.png").is_file())
            and (not trajectories or (d / "trajectory.csv").is_file()))


def _write_run(runs_dir: Path, run: Run, files: dict[str, bytes], info: dict[str, Any]) -> None:
    """All of a run's files appear at once (a killed sweep leaves no half-written run)."""
    tmp = runs_dir / f".tmp-{run.run_id}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for name, data in files.items():
        (tmp / name).write_bytes(data)
    (tmp / "scenario.json").write_text(json.dumps(run.cfg.redacted_dict(), indent=2,
                                                  sort_keys=True) + "\n")  # no fleet key
    (tmp / "run.json").write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")
    final = runs_dir / run.run_id
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)


def _redacted(spec: dict[str, Any]) -> dict[str, Any]:
    """The sweep's description without the fleet key (sweep.json is a result file)."""
    from common.config import REDACTED

    for k in ("security.key_hex",):
        if spec["set"].get(k):
            spec["set"] = {**spec["set"], k: REDACTED}
        if k in spec["vary"]:
            spec["vary"] = {**spec["vary"], k: REDACTED}
    return spec


def run_sweep(spec: SweepSpec, out: str | Path, *, backend: Any = None,
              retry_failed: bool = False, figures: bool | Callable[[Run], bool] = False,
              trajectories: bool = False,
              progress: bool = True, plots: bool = True,
              on_result: Callable[[Run, dict[str, Any]], None] | None = None) -> SweepResult:
    """Run every run of ``spec`` not already complete in ``out``; write the tables and plots."""
    out = Path(out)
    runs = expand(spec)
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    for stale in runs_dir.glob(".tmp-*"):  # left by a sweep killed while writing a run
        shutil.rmtree(stale, ignore_errors=True)
    code = code_version()
    (out / "sweep.json").write_text(json.dumps(
        {"sweep": _redacted(spec.to_dict()), "code_version": code,
         "runs": [{"id": r.run_id, "point": r.point, "seed": r.seed} for r in runs]},
        indent=2, sort_keys=True) + "\n")
    res = SweepResult(runs, {}, out=out)
    todo: list[Run] = []

    def figure(r: Run) -> bool:
        return figures(r) if callable(figures) else figures

    for r in runs:
        d = runs_dir / r.run_id
        if _complete(d, figure(r), trajectories):
            res.reused.append(r.run_id)
        elif (d / "failed.json").is_file() and not retry_failed:
            res.failed[r.run_id] = json.loads((d / "failed.json").read_text()).get("error", "")
        else:
            todo.append(r)
    by_id = {r.run_id: r for r in runs}
    # Longest first (a stable sort: equal runs in table order): the last runs to finish are
    # short ones, and no core idles long at the end. The tables are in table order whatever
    # order the runs ran in.
    todo.sort(key=lambda r: -cost(r.cfg))
    jobs: list[Job] = [(r.run_id, scenario_dict(r.cfg), figure(r), trajectories, spec.order)
                       for r in todo]
    from tqdm import tqdm

    bar = tqdm(total=len(runs), initial=len(runs) - len(todo), unit="run", desc="hsurf sweep",
               disable=not progress, dynamic_ncols=True)
    bar.set_postfix(failed=len(res.failed), refresh=False)
    backend = backend if backend is not None else LocalBackend()
    plotted = False
    try:
        if jobs:
            with backend:
                if progress:
                    bar.write(f"hsurf sweep: {len(jobs)} runs to do on {backend.name}, "
                              f"{len(runs) - len(jobs)} already in {out}")
                for got in backend.map_unordered(execute_run, jobs):
                    run = by_id[got["id"]]
                    if got["ok"] and got["code"] != code:
                        got = {**got, "ok": False, "error": f"the worker runs code version "
                             f"{got['code']}, this sweep {code}: install the same hsurf there"}
                    info = {"id": run.run_id, "point": run.point, "seed": run.seed,
                            "code_version": code}
                    if got["ok"]:
                        _write_run(runs_dir, run, got["files"], info)
                        res.ran.append(run.run_id)
                        res.failed.pop(run.run_id, None)
                    else:
                        _write_run(runs_dir, run, {"failed.json": (json.dumps(
                            {"error": got["error"], "traceback": got.get("traceback", "")},
                            indent=2) + "\n").encode()}, info)
                        res.failed[run.run_id] = got["error"]
                    if on_result is not None:
                        on_result(run, got)
                    bar.update(1)
                    bar.set_postfix(failed=len(res.failed), refresh=False)
                if plots and isinstance(backend, LocalBackend):
                    # The workers, idle now, draw the plots side by side (a sweep's last
                    # seconds were one process drawing them while the others waited).
                    _read_metrics(res, runs, runs_dir)
                    plot_all(out, runs, spec.fields, res.metrics, backend=backend)
                    plotted = True
    finally:
        bar.close()
        _read_metrics(res, runs, runs_dir)
        write_tables(out, runs, spec.fields, res.metrics, res.failed,
                     plots=plots and not plotted)
    return res


def _read_metrics(res: SweepResult, runs: list[Run], runs_dir: Path) -> None:
    for r in runs:
        p = runs_dir / r.run_id / "metrics.json"
        if r.run_id not in res.metrics and p.is_file():
            res.metrics[r.run_id] = json.loads(p.read_text())


def write_tables(out: Path, runs: list[Run], fields: tuple[str, ...],
                 metrics: dict[str, dict[str, Any]], failed: dict[str, str], *,
                 plots: bool = True) -> None:
    write_csv(out / "results.csv", *tidy_rows(runs, fields, metrics))
    write_csv(out / "summary.csv", *summary_rows(runs, fields, metrics))
    fail_path = out / "failures.csv"
    if failed:
        from hsurf.sweep.results import cell

        write_csv(fail_path, ["run", *fields, "seed", "error"],
                  [[r.run_id, *(cell(r.point.get(f)) for f in fields), str(r.seed),
                    failed[r.run_id]] for r in runs if r.run_id in failed])
    elif fail_path.exists():
        fail_path.unlink()
    if plots:
        plot_all(out, runs, fields, metrics)
