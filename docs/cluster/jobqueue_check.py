"""Check dask-jobqueue with this distributed, without SLURM: dask-jobqueue's own ``LocalCluster``
runs its generated job scripts as local processes (``bash job_script.sh`` instead of
``sbatch``), and build-targets' Dask executor builds sessions on the workers they start.

    python docs/cluster/jobqueue_check.py --raw-root /tmp/demo/raw --session 4 --out /tmp/jq \\
        [--reference /tmp/bench_cluster/pool1]

``--reference``: a process-pool build of the same sessions to compare the stores with.
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import version
from pathlib import Path

import dask
from dask_jobqueue.local import LocalCluster

from uscenes_tools.build.cluster import SCHEDULER_CONFIG, DaskStats, build_sessions, connect
from uscenes_tools.config import load_pipeline
from uscenes_tools.sessions import parse_sessions, session_dirname


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--raw-root", type=Path, required=True)
    parser.add_argument("--session", default="4")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--reference", type=Path)
    args = parser.parse_args()
    print(", ".join(f"{p} {version(p)}" for p in ("dask", "distributed", "dask-jobqueue")))
    sessions = parse_sessions(args.session)
    with dask.config.set(SCHEDULER_CONFIG), LocalCluster(cores=2, processes=2, memory="8GB") as cluster:
        print(cluster.job_script())
        cluster.scale(jobs=1)
        with connect(cluster.scheduler_address) as connection:
            connection.client.wait_for_workers(2, timeout=120)
            stats = DaskStats()
            for result in build_sessions(connection.client, sessions, args.raw_root, args.out, load_pipeline(),
                                         stats=stats):
                if result.error is not None:
                    sys.exit(f"{session_dirname(result.session)}: {result.error}")
                print(f"{session_dirname(result.session)}: {result.summary.frames_written} frames written")
            print(f"{stats.submitted} tasks on {len(stats.workers)} workers of the job script")
    if args.reference:
        sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
        from compare_stores import compare_session

        for session in sessions:
            name = session_dirname(session)
            lines = compare_session(args.reference / name, args.out / name)
            print(f"{name} against {args.reference}: {'identical' if not lines else lines}")


if __name__ == "__main__":
    main()
