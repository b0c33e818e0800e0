"""hsurf sweep on a dask-jobqueue cluster, as docs/sweeps.md's SLURM/PBS section does it: the
cluster object made in Python, its client handed to the sweep (``DaskBackend(client=...)``).

No batch system here, so the judge is dask-jobqueue's own ``LocalCluster``: the same
``JobQueueCluster`` machinery as ``SLURMCluster`` and ``PBSCluster`` (job scripts, ``scale(jobs=)``,
workers that start as separate processes from the job script), with a shell instead of
``sbatch``. The same sweep on local workers writes the same tables, byte for byte. And the
docs' ``SLURMCluster`` arguments make the job script they mean (partition, one thread)."""

from __future__ import annotations

import os
from pathlib import Path

from dask_jobqueue import SLURMCluster
from dask_jobqueue.local import LocalCluster
from distributed import Client

from hsurf.sweep import DaskBackend, LocalBackend, build_spec, run_sweep
from tests.integration.test_sweep import _files

SPEC = dict(base={"agents": 2, "duration_s": 40.0, "behaviour": "heb-fencing"},
            vary=["controller.surge_n=0.4,0.8", "agents=1,2"], seeds=1)


def test_a_jobqueue_cluster_s_client_runs_the_sweep_local_workers_would(tmp_path: Path) -> None:
    spec = build_spec(**SPEC)
    local = run_sweep(spec, tmp_path / "local", backend=LocalBackend(2), progress=False,
                      plots=False)
    with LocalCluster(cores=1, processes=1, memory="1GB", walltime="00:30:00",
                      local_directory=str(tmp_path / "jobs")) as cluster:
        assert "distributed.cli.dask_worker" in cluster.job_script()
        cluster.scale(jobs=2)  # two "batch jobs", one worker each
        with Client(cluster) as client:
            client.wait_for_workers(2, timeout=120)
            pids = client.run(os.getpid)
            assert len(set(pids.values())) == 2 and os.getpid() not in pids.values()
            jq = run_sweep(spec, tmp_path / "jq", backend=DaskBackend(client=client),
                           progress=False, plots=False)
    assert len(local.ran) == len(jq.ran) == 4 and not local.failed and not jq.failed
    a, b = _files(tmp_path / "local"), _files(tmp_path / "jq")
    assert a.keys() == b.keys() and "results.csv" in a
    for name in a:
        assert a[name] == b[name], name


def test_the_docs_slurm_arguments_make_the_job_script_they_mean() -> None:
    with SLURMCluster(cores=1, processes=1, memory="2GB", walltime="02:00:00",
                      job_extra_directives=["--partition=short"]) as cluster:
        script = cluster.job_script()
    assert "#SBATCH --partition=short" in script and "#SBATCH -t 02:00:00" in script
    assert "--nthreads 1" in script  # one thread per worker: a run is pure Python
