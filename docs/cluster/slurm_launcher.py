"""Build targets on a SLURM cluster: dask-jobqueue submits worker jobs, build-targets runs here
as the Dask client (docs/cluster.md). Run it on a login node, or in a small SLURM job of its own:

    python docs/cluster/slurm_launcher.py --raw-root /shared/uscenes/raw --out /shared/uscenes/targets \\
        --venv /shared/uscenes/.venv --queue cpu --jobs 8 --cores 16 --memory 64GB --walltime 04:00:00

Every worker job is one node's share: ``--cores`` one-thread worker processes (a scene task is
one core's work), each with ``--memory`` / ``--cores`` of memory, a numba cache on node-local
disk, and the toolkit of ``--venv``, which must be the client's (the versions are checked on
connect). ``--raw-root`` and ``--out`` must be on a POSIX filesystem that every node mounts.
"""

from __future__ import annotations

import argparse
import subprocess
import sys

import dask
from dask.utils import parse_bytes
from dask_jobqueue import SLURMCluster

from uscenes_tools.build.cluster import SCHEDULER_CONFIG, worker_memory_bytes


def make_cluster(*, queue: str | None, account: str | None, cores: int, memory: str, walltime: str,
                 venv: str) -> SLURMCluster:
    """A SLURMCluster whose jobs each run ``cores`` one-thread worker processes."""
    per_worker = parse_bytes(memory) / cores
    if per_worker < worker_memory_bytes():
        raise SystemExit(f"--memory {memory} over {cores} workers is {per_worker / 2**30:.2f} GiB a worker, "
                         f"under the {worker_memory_bytes() / 2**30:.2f} GiB one scene may need at the "
                         "reader's limits: give a job more memory or fewer cores")
    with dask.config.set(SCHEDULER_CONFIG):  # the scheduler runs in this process
        return SLURMCluster(
            queue=queue, account=account, cores=cores, processes=cores, memory=memory, walltime=walltime,
            python=f"{venv}/bin/python",  # the workers' interpreter: the venv's, not this one's
            local_directory="$TMPDIR",  # worker scratch on the node, not the shared filesystem
            job_script_prologue=[
                f"source {venv}/bin/activate",
                "export OMP_NUM_THREADS=1",  # one core per worker process
                # node-local; the workers add the host name (uscenes_tools.build.cluster)
                'export NUMBA_CACHE_DIR="${TMPDIR:-/tmp}/uscenes-numba"',
            ],
            scheduler_options={"dashboard_address": ":8787"},
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--raw-root", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--venv", required=True, help="the toolkit's virtual environment, on the shared filesystem")
    parser.add_argument("--session", default="all")
    parser.add_argument("--queue")
    parser.add_argument("--account")
    parser.add_argument("--jobs", type=int, default=8, help="worker jobs (one node each)")
    parser.add_argument("--cores", type=int, default=16, help="worker processes of a job")
    parser.add_argument("--memory", default="64GB", help="memory of a job")
    parser.add_argument("--walltime", default="04:00:00")
    parser.add_argument("--print-job-script", action="store_true", help="print the job script and stop")
    args = parser.parse_args()
    cluster = make_cluster(queue=args.queue, account=args.account, cores=args.cores, memory=args.memory,
                           walltime=args.walltime, venv=args.venv)
    with cluster:
        if args.print_job_script:
            print(cluster.job_script())
            return
        cluster.scale(jobs=args.jobs)  # the scenes start as soon as the first job's workers join
        print(f"scheduler {cluster.scheduler_address}, dashboard {cluster.dashboard_link}", flush=True)
        command = ["uscenes-tools", "build-targets", "--session", args.session, "--raw-root", args.raw_root,
                   "--out", args.out, "--executor", "dask", "--scheduler", cluster.scheduler_address]
        sys.exit(subprocess.run(command).returncode)


if __name__ == "__main__":
    main()
