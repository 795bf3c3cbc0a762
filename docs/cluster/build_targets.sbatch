#!/usr/bin/env bash
# build-targets on SLURM without dask-jobqueue: one allocation of 8 nodes runs the Dask
# scheduler and the client (build-targets) on its first node and one worker per core on every
# node (docs/cluster.md). The equivalent of docs/cluster/slurm_launcher.py.
#
#   sbatch docs/cluster/build_targets.sbatch
#
#SBATCH --job-name=uscenes-build
#SBATCH --nodes=8
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=16
#SBATCH --mem=64G
#SBATCH --time=04:00:00
set -euo pipefail

SHARED=/shared/uscenes                      # a POSIX filesystem every node mounts
source "$SHARED/.venv/bin/activate"         # the same uscenes-tools[cluster] on every node
export OMP_NUM_THREADS=1
export DASK_DISTRIBUTED__SCHEDULER__WORKER_SATURATION=1.0   # one scene at a time per worker
scheduler_file="$SHARED/run/scheduler-$SLURM_JOB_ID.json"
mkdir -p "$SHARED/run"
trap 'kill $(jobs -p) 2>/dev/null || true' EXIT

dask scheduler --scheduler-file "$scheduler_file" --dashboard-address :8787 &
while [ ! -s "$scheduler_file" ]; do sleep 1; done

# One-thread worker processes, one per core; the job's memory shared among them (5 % kept for
# the node); numba's cache and the workers' scratch on node-local disk.
worker_memory="$(( SLURM_MEM_PER_NODE * 95 / 100 / SLURM_CPUS_PER_TASK ))MiB"
srun --ntasks-per-node=1 --export=ALL,NUMBA_CACHE_DIR=/tmp/uscenes-numba \
  dask worker --scheduler-file "$scheduler_file" --nworkers "$SLURM_CPUS_PER_TASK" --nthreads 1 \
  --memory-limit "$worker_memory" --local-directory /tmp &

uscenes-tools build-targets --session all --raw-root "$SHARED/raw" --out "$SHARED/targets" \
  --executor dask --scheduler "$scheduler_file" --brief
