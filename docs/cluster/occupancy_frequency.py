"""A dataset-wide statistic read lazily with xarray + dask (docs/cluster.md): the per-cell
occupancy frequency over every training session, the map the prior model fits, computed from
the stores alone and compared with ``aquabev.train.prior_counts``.

    python docs/cluster/occupancy_frequency.py --targets /tmp/demo/targets [--scheduler local:2]

Each session's ``targets.zarr`` opens as an xarray Dataset of dask arrays (one dask chunk per
Zarr shard); the sessions are concatenated along ``frame`` and reduced without holding more than
a few shards per worker. ``--scheduler`` runs the reduction on a Dask cluster (local:N, or an
address); without it, dask's threads in this process.
"""

from __future__ import annotations

import argparse
import contextlib
import time
from pathlib import Path

import numpy as np
import xarray as xr
import zarr

from uscenes_tools.sessions import DEFAULT_SPLIT, session_dirname
from uscenes_tools.store import SUCCESS_NAME, ZARR_NAME
from uscenes_tools.targets_format import OCCUPIED


def open_sessions(targets: Path, sessions: tuple[int, ...]) -> xr.Dataset:
    """The per-frame target arrays of ``sessions``, lazily, one after another along ``frame``.

    Only complete sessions (``_SUCCESS``) are read; the image bytes, whose dimension is bytes
    rather than frames, are left out.
    """
    paths = []
    for session in sessions:
        directory = targets / session_dirname(session)
        if not (directory / SUCCESS_NAME).is_file():
            raise SystemExit(f"{directory}: incomplete session (no {SUCCESS_NAME}); build it first")
        paths.append(directory / ZARR_NAME)
    # One dask chunk per shard: chunks={} would give one per Zarr chunk (a frame), thousands of
    # tasks of microseconds each.
    shard = zarr.open_array(paths[0] / "grid", mode="r").shards[0]
    return xr.open_mfdataset(paths, engine="zarr", combine="nested", concat_dim="frame", data_vars="minimal",
                             coords="minimal", compat="override", consolidated=False, chunks={"frame": shard},
                             drop_variables=["rgb_bytes", "rgb_offsets"])


def occupancy_frequency(ds: xr.Dataset) -> xr.DataArray:
    """Per cell: frames with it occupied / frames with it observed (0 where never observed)."""
    occupied = (ds["grid"] == OCCUPIED).sum("frame")
    observed = ds["observed"].sum("frame")
    return occupied / np.maximum(observed, 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", type=Path, required=True)
    parser.add_argument("--sessions", default=",".join(map(str, DEFAULT_SPLIT["train"])))
    parser.add_argument("--scheduler", help="local:N or a scheduler address (default: dask's threads here)")
    args = parser.parse_args()
    sessions = tuple(int(s) for s in args.sessions.split(","))
    with contextlib.ExitStack() as stack:
        if args.scheduler:
            from uscenes_tools.build.cluster import connect

            stack.enter_context(connect(args.scheduler))  # becomes dask's default scheduler
        ds = open_sessions(args.targets, sessions)
        print(f"sessions {list(sessions)}: {ds.sizes['frame']} frames, grid {ds.sizes['x']} x {ds.sizes['y']}, "
              f"{ds['grid'].data.npartitions} dask chunks of grid")
        start = time.perf_counter()
        frequency = occupancy_frequency(ds).compute().to_numpy()
        seconds = time.perf_counter() - start
    print(f"xarray + dask: {seconds:.2f} s; mean frequency {frequency.mean():.6f}, max {frequency.max():.4f}")

    from aquabev.data import ShardDataset  # the prior's own counts, read frame block by block
    from aquabev.train import prior_counts

    start = time.perf_counter()
    prior = prior_counts(ShardDataset(args.targets, sessions, (64, 112))).frequency()
    print(f"aquabev prior_counts: {time.perf_counter() - start:.2f} s")
    difference = np.abs(frequency - prior)
    print(f"largest difference per cell: {difference.max():.3g} ({'identical' if difference.max() == 0 else 'differs'})")


if __name__ == "__main__":
    main()
