"""Where the runs of a sweep run: worker processes on this machine, or a Dask cluster.

A worker is handed the resolved scenario as JSON data and returns the run's files as bytes
(``metrics.json``, and the trajectory or figure only when asked); the coordinating process writes
them. So workers need no shared file system, and the results are the same bytes whichever
machine ran them (the simulation is deterministic for a scenario; the worker's code version is
returned and checked).

Local workers are ``spawn``-ed processes that stay up for the whole sweep (the imports are paid
once per worker, not per run); ``spawn`` because ``fork`` after a Zenoh session breaks Zenoh.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time
import traceback
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

# run id, scenario data, figure?, trajectory?, order of events (hsurf.simulation.in_process)
Job = tuple[str, dict[str, Any], bool, bool, str]


def execute_run(job: Job) -> dict[str, Any]:
    """Run one scenario (in a worker). Never raises: a failure is returned with its traceback."""
    rid, scenario, figure, trajectory, order = job
    t0 = time.perf_counter()
    try:
        from common.config import from_dict
        from hsurf.simulation import run_scenario, trajectory_csv
        from hsurf.sweep.spec import code_version

        cfg = from_dict(scenario)
        res = run_scenario(cfg, None, figure=False, order=order)
        files = {"metrics.json": (json.dumps(res.metrics, indent=2, sort_keys=True)
                                  + "\n").encode()}
        if trajectory:
            files["trajectory.csv"] = trajectory_csv(res.swarm.recorder).encode()
        if figure:
            import tempfile
            from pathlib import Path

            from hsurf.figures import run_figure

            with tempfile.TemporaryDirectory() as d:
                p = Path(d) / "figure.png"
                run_figure(cfg, res.swarm.recorder, res.metrics, p)
                files["figure.png"] = p.read_bytes()
        return {"id": rid, "ok": True, "files": files, "code": code_version(),
                "wall_s": time.perf_counter() - t0}
    except Exception as e:  # a failed run is a row of the sweep's failures, not a dead sweep
        return {"id": rid, "ok": False, "error": f"{type(e).__name__}: {e}",
                "traceback": traceback.format_exc(), "wall_s": time.perf_counter() - t0}


def _warm() -> None:
    """Pay the simulation's imports once per worker, before its first run."""
    import hsurf.simulation  # noqa: F401
    from hsurf.sweep.spec import code_version

    code_version()


class LocalBackend:
    """``jobs`` spawned worker processes that stay up across runs."""

    def __init__(self, jobs: int | None = None) -> None:
        self.jobs = max(1, jobs or os.cpu_count() or 1)
        self.name = f"{self.jobs} local worker process{'es' if self.jobs > 1 else ''}"
        self._ex: ProcessPoolExecutor | None = None

    def __enter__(self) -> LocalBackend:
        self._ex = ProcessPoolExecutor(max_workers=self.jobs, initializer=_warm,
                                       mp_context=multiprocessing.get_context("spawn"))
        return self

    def __exit__(self, *exc: object) -> None:
        if self._ex is not None:
            self._ex.shutdown(wait=exc[0] is None, cancel_futures=True)

    def map_unordered(self, fn: Callable[[Job], dict[str, Any]],
                      jobs: list[Job]) -> Iterator[dict[str, Any]]:
        assert self._ex is not None
        # At most a few jobs in flight per worker: an interrupted sweep leaves little queued.
        pending: set[Future[dict[str, Any]]] = set()
        it = iter(jobs)
        for job in it:
            pending.add(self._ex.submit(fn, job))
            if len(pending) >= 2 * self.jobs:
                break
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                nxt = next(it, None)
                if nxt is not None:
                    pending.add(self._ex.submit(fn, nxt))
                yield f.result()


class DaskBackend:
    """Runs on a Dask cluster: ``address`` of its scheduler (``tcp://HOST:8786``), or a
    ``distributed.Client`` made elsewhere (e.g. on a dask-jobqueue SLURM or PBS cluster)."""

    def __init__(self, address: str | None = None, client: Any = None) -> None:
        self.address = address
        self._client = client
        self._own = client is None
        self.name = f"Dask cluster {address}" if address else "Dask cluster"

    def __enter__(self) -> DaskBackend:
        if self._client is None:
            try:
                from distributed import Client
            except ImportError:
                from common.config import ConfigError

                raise ConfigError("--cluster", self.address, "needs Dask: pip install "
                                  "'hsurf[cluster]'") from None
            try:
                self._client = Client(self.address, timeout="30s")
            except OSError as e:
                from common.config import ConfigError

                raise ConfigError("--cluster", self.address, f"no Dask scheduler answers "
                                  f"there ({e})") from None
        n = len(self._client.scheduler_info().get("workers", {}))
        self.name = f"Dask cluster {self.address or self._client.scheduler.address} ({n} workers)"
        return self

    def __exit__(self, *exc: object) -> None:
        if self._own and self._client is not None:
            self._client.close()

    def map_unordered(self, fn: Callable[[Job], dict[str, Any]],
                      jobs: list[Job]) -> Iterator[dict[str, Any]]:
        from distributed import as_completed

        futures = {self._client.submit(fn, job, key=f"hsurf-run-{job[0]}", pure=False): job[0]
                   for job in jobs}
        try:
            for f in as_completed(list(futures)):
                try:
                    yield f.result()
                except Exception as e:  # the worker died or the task was lost
                    yield {"id": futures[f], "ok": False, "error": f"{type(e).__name__}: {e}",
                           "traceback": "", "wall_s": 0.0}
        finally:
            for f in futures:
                f.cancel()
