"""hsurf sweep for real: local worker processes, a Dask cluster of separate processes, resume.

The Dask cluster is the real thing: ``dask scheduler`` and two ``dask worker`` processes started
here on free localhost ports (not a LocalCluster in this process); the same sweep run locally
writes the same result tables, byte for byte.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from distributed import Client

from hsurf.launcher import free_tcp_port
from hsurf.sweep import DaskBackend, LocalBackend, build_spec, run_sweep

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
SPEC = dict(base={"agents": 2, "duration_s": 60.0},
            vary=["controller.surge_n=0.4,0.8", "behaviour=heb-fencing,heb-milling"], seeds=2)


def _files(out: Path) -> dict[str, bytes]:
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and p.name != "run.json" and "plots" not in p.parts}


@pytest.fixture
def dask_cluster(tmp_path: Path):
    port = free_tcp_port()
    addr = f"tcp://127.0.0.1:{port}"
    logs = tmp_path / "dask-logs"
    logs.mkdir()
    stack = contextlib.ExitStack()
    procs = []
    # ``dask scheduler`` / ``dask worker``, as a user starts them (python -m dask: this Python).
    for name, args in [("scheduler", ["scheduler", "--host", "127.0.0.1", "--port", str(port),
                                      "--dashboard-address", ":0", "--no-show"]),
                       *[(f"worker{i}", ["worker", addr, "--nworkers", "1", "--nthreads", "1",
                                         "--no-dashboard", "--local-directory",
                                         str(tmp_path / f"w{i}")]) for i in range(2)]]:
        log = stack.enter_context(open(logs / f"{name}.log", "w"))  # noqa: SIM115
        procs.append(subprocess.Popen([sys.executable, "-m", "dask", *args], env=ENV,
                                      stdout=log, stderr=subprocess.STDOUT,
                                      start_new_session=True))
    try:
        with Client(addr, timeout="120s") as c:
            c.wait_for_workers(2, timeout=120)
            workers = c.scheduler_info()["workers"]
            assert len(workers) == 2
            # Separate processes, none of them this one.
            pids = c.run(os.getpid)
            assert len(set(pids.values())) == 2 and os.getpid() not in pids.values()
        yield addr
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        stack.close()


def test_dask_cluster_and_local_workers_write_the_same_tables(tmp_path: Path,
                                                              dask_cluster: str) -> None:
    spec = build_spec(**SPEC)
    local = run_sweep(spec, tmp_path / "local", backend=LocalBackend(2), progress=False,
                      plots=False)
    dask = run_sweep(spec, tmp_path / "dask", backend=DaskBackend(dask_cluster), progress=False,
                     plots=False)
    assert len(local.ran) == len(dask.ran) == 8 and not local.failed and not dask.failed
    a, b = _files(tmp_path / "local"), _files(tmp_path / "dask")
    assert a.keys() == b.keys()
    assert "results.csv" in a and "summary.csv" in a
    for name in a:
        assert a[name] == b[name], name
    rows = a["results.csv"].decode().splitlines()
    assert rows[0].startswith("run,controller.surge_n,behaviour,seed,node,")
    assert len(rows) == 1 + 8 * 3  # one row per run and agent plus one per run
    assert sum(r.split(",")[4] == "run" for r in rows[1:]) == 8


def test_a_sweep_killed_half_way_resumes_without_rerunning(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    # The longest run first (hsurf.sweep.spec.cost), then one almost as long: the kill lands
    # while that one runs.
    cmd = [sys.executable, "-m", "hsurf.cli", "sweep", "--agents", "1", "--out", str(out),
           "--vary", "duration_s=1500,1600", "--seeds", "1", "--jobs", "1", "-q"]
    p = subprocess.Popen(cmd, env=ENV, start_new_session=True, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    runs = out / "runs"

    def finished() -> list[Path]:
        # Not the .tmp-* folder of a run being written (pathlib's * matches dot names too).
        return sorted(f for f in runs.glob("*/metrics.json") if not f.parent.name.startswith(".")
                      ) if runs.is_dir() else []

    deadline = time.monotonic() + 300
    while len(finished()) < 1 and p.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    os.killpg(p.pid, signal.SIGKILL)  # the coordinator and its workers, mid-sweep
    p.wait()
    done_before = {f.parent.name: f.stat().st_mtime_ns for f in finished()}
    assert len(done_before) == 1, "the sweep was to be killed half-way"
    assert not (out / "results.csv").exists()

    ran: list[str] = []
    spec = build_spec(base={"agents": 1}, vary=["duration_s=1500,1600"], seeds=1)
    res = run_sweep(spec, out, backend=LocalBackend(1), progress=False, plots=False,
                    on_result=lambda run, r: ran.append(run.run_id))
    assert set(res.reused) == set(done_before)
    assert set(ran).isdisjoint(done_before) and len(ran) == 1
    for rid, mtime in done_before.items():
        assert (runs / rid / "metrics.json").stat().st_mtime_ns == mtime
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 2
    assert not list(runs.glob(".tmp-*"))

    # A third start runs nothing; the table is the same bytes.
    again = run_sweep(spec, out, backend=LocalBackend(1), progress=False, plots=False)
    assert again.ran == [] and len(again.reused) == 2
    assert (out / "results.csv").read_text().splitlines() == rows


def test_the_longest_runs_run_first_and_the_table_stays_in_its_order(tmp_path: Path) -> None:
    spec = build_spec(base={"duration_s": 20.0}, vary=["agents=1,5,3", "duration_s=20,40"],
                      seeds=1)
    ran: list[tuple[int, float]] = []
    run_sweep(spec, tmp_path, backend=LocalBackend(1), progress=False, plots=False,
              on_result=lambda run, r: ran.append((run.cfg.agents, run.cfg.duration_s)))
    # One worker runs them in the order handed out: simulated seconds x (agents + 5).
    assert ran == [(5, 40.0), (3, 40.0), (1, 40.0), (5, 20.0), (3, 20.0), (1, 20.0)]
    rows = [r.split(",") for r in (tmp_path / "results.csv").read_text().splitlines()[1:]]
    points = [(int(r[1]), float(r[2])) for r in rows if r[4] == "run"]
    assert points == [(1, 20.0), (1, 40.0), (5, 20.0), (5, 40.0), (3, 20.0), (3, 40.0)]


def test_the_workers_draw_the_plots_this_process_would(tmp_path: Path) -> None:
    from hsurf.sweep.results import plot_all

    spec = build_spec(base={"duration_s": 20.0}, vary=["agents=1,2", "controller.surge_n=0.4,0.8"],
                      seeds=2)
    res = run_sweep(spec, tmp_path / "s", backend=LocalBackend(2), progress=False)
    by_workers = {p.name: p.read_bytes() for p in sorted((tmp_path / "s" / "plots").iterdir())}
    here = plot_all(tmp_path / "here", res.runs, spec.fields, res.metrics)
    assert len(here) >= 2 * 5 and {p.name: p.read_bytes() for p in here} == by_workers
    assert all(b.startswith(b"\x89PNG") for b in by_workers.values())


def test_failed_runs_are_kept_and_retried_on_request(tmp_path: Path) -> None:
    spec = build_spec(base={"agents": 1, "duration_s": 10.0}, vary=["controller.window=3,4"])
    res = run_sweep(spec, tmp_path, backend=LocalBackend(1), progress=False, plots=False)
    assert len(res.ran) == 2
    # Simulate a failure recorded by an earlier sweep (e.g. a worker that ran out of memory).
    victim = tmp_path / "runs" / res.ran[1]
    (victim / "metrics.json").unlink()
    (victim / "failed.json").write_text(json.dumps({"error": "MemoryError: boom"}))
    res2 = run_sweep(spec, tmp_path, backend=LocalBackend(1), progress=False, plots=False)
    assert res2.ran == [] and res2.failed == {res.ran[1]: "MemoryError: boom"}
    assert "MemoryError: boom" in (tmp_path / "failures.csv").read_text()
    res3 = run_sweep(spec, tmp_path, backend=LocalBackend(1), progress=False, plots=True,
                     retry_failed=True)
    assert res3.ran == [res.ran[1]] and not res3.failed
    assert not (tmp_path / "failures.csv").exists()
    assert (tmp_path / "plots" / "mre_m__controller.window.png").stat().st_size > 1000


def test_reproduce_paper_is_a_sweep(tmp_path: Path) -> None:
    from hsurf.reproduce import ROWS, reproduce_paper

    by_id = {r.id: r for r in ROWS}  # by name: rows are added to the table over time
    rows = (by_id["t6-heb-fencing-1"], by_id["t7-heb-milling-1"])  # a fencing, a milling row
    entries = reproduce_paper(tmp_path, seeds=2, duration_s=40.0, jobs=2, rows=rows,
                              progress=False)
    assert [e["id"] for e in entries] == [r.id for r in rows]
    assert set(entries[1]["ours"]) == {"mre_m", "sigma_m", "mu_m"}
    assert all(len(e["runs"]) == 2 for e in entries)
    for e in entries:
        assert (tmp_path / e["figure"]).stat().st_size > 1000
        assert all((tmp_path / r / "metrics.json").is_file() for r in e["runs"])
    table = (tmp_path / "results.csv").read_text().splitlines()
    # the paper's fencing rows override controller.fence_guard: a column of its own
    assert table[0].startswith("run,name,behaviour,shape,agents,controller.fence_guard,seed,node,")
    assert len(table) == 1 + 2 * (1 + 1) + 2 * (1 + 1)
    assert "| HEB Milling, circle 30 m, 1 agent | sigma_m |" in (tmp_path / "paper.md").read_text()
    # Started again: nothing is run, the same results.
    before = (tmp_path / "results.json").read_bytes()
    reproduce_paper(tmp_path, seeds=2, duration_s=40.0, jobs=1, rows=rows, progress=False)
    assert (tmp_path / "results.json").read_bytes() == before


def test_a_sweep_runs_in_the_order_asked_and_keeps_the_orders_apart(tmp_path: Path) -> None:
    """``hsurf sweep --order asyncio`` (the old reference) runs each point in asyncio's order,
    as ``hsurf run --order asyncio``; the default is lockstep's. The two never share a run."""
    from common.config import load
    from hsurf.simulation import run_scenario

    base = {"agents": 2, "duration_s": 40.0}
    got = {}
    for order in ("lockstep", "asyncio"):
        spec = build_spec(base=base, order=order)
        res = run_sweep(spec, tmp_path, backend=LocalBackend(1), progress=False, plots=False)
        (rid,) = [r.run_id for r in res.runs]
        assert res.ran == [rid]  # the other order's run in the same folder was not reused
        got[order] = res.metrics[rid]["run"]
        want = run_scenario(load(None, base), order=order).metrics["run"]
        assert got[order] == want
    assert got["asyncio"] != got["lockstep"]
    assert json.loads((tmp_path / "sweep.json").read_text())["sweep"]["order"] == "asyncio"
    with pytest.raises(Exception, match="order"):
        build_spec(base=base, order="fifo")
