"""Ray-casting speed: exact numba traversal vs. the straightforward numpy sampler.

Realistic frames: 16,384 returns from 2-3 scan origins near (0, 0) (the vehicle moves a few
centimetres between scans, so some origins lie just behind the grid's x = 0 face), ranges 0.5-15 m
inside the 90 deg sector, elevation up to +-20 deg folded into the horizontal range. The
default 100 x 150 grid (0.1 m). JIT compilation is excluded (one warm-up call).

``--log LOG`` also times the frames of a recorded scene (e.g. the demo's
``data/raw/session_02/scene_000.mcap``), accumulated by the build's own frame recipe: a real
beam pattern, whose discrete beams and ranges give the sweep other work than uniform rays.

    taskset -c 0 .venv/bin/python benchmarks/bench_raycast.py [--frames 300] [--sampler-frames 5] [--log LOG]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from uscenes_tools.config import GridConfig
from uscenes_tools.raycast import raycast_bev, raycast_bev_indexed, raycast_bev_sampled


def synthetic_frame(rng: np.random.Generator, num_points: int = 16384):
    """(N, 2) endpoints, (S, 2) origins, (N,) scan index of one accumulated frame."""
    num_scans = int(rng.integers(2, 4))
    origins = rng.normal(0.0, 0.08, size=(num_scans, 2))
    scan_index = np.sort(rng.integers(0, num_scans, size=num_points))
    azimuth = rng.uniform(-np.pi / 4, np.pi / 4, size=num_points)
    elevation = rng.uniform(-np.radians(20), np.radians(20), size=num_points)
    slant = rng.uniform(0.5, 15.0, size=num_points)
    horizontal = slant * np.cos(elevation)
    endpoints = origins[scan_index] + np.stack(
        [horizontal * np.cos(azimuth), horizontal * np.sin(azimuth)], axis=1
    )
    return endpoints.astype(np.float32), origins.astype(np.float32), scan_index.astype(np.int16)


def recorded_frames(log: Path, limit: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(endpoints, origins, scan index) of up to ``limit`` written frames of a recorded scene."""
    from uscenes_tools.align import align_scene
    from uscenes_tools.config import load_pipeline
    from uscenes_tools.frame_recipe import frame_cloud
    from uscenes_tools.rosio import read_streams

    cfg = load_pipeline()
    streams = read_streams(log, cfg)
    alignment = align_scene(streams.images, streams.scans, streams.poses, streams.static_transforms,
                            streams.camera_info, cfg)
    frames = []
    for frame in alignment.frames:
        cloud = None if frame.drop_reason else frame_cloud(alignment, frame, cfg, 0, log.stem)
        if cloud is not None and len(frames) < limit:
            frames.append((cloud.points[:, :2], cloud.origins[:, :2], cloud.scan_index))
    return frames


def median_ms(fn, frames) -> tuple[float, float]:
    """Median wall-clock and thread-CPU milliseconds per frame.

    The CPU time is what this thread ran: on a machine shared with other work (load above the
    number of cores) the wall clock also counts time the scheduler gave to others.
    """
    wall, cpu = [], []
    for frame in frames:
        w0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        fn(*frame)
        cpu.append(time.thread_time_ns() - c0)
        wall.append(time.perf_counter_ns() - w0)
    return 1e-6 * float(np.median(wall)), 1e-6 * float(np.median(cpu))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--sampler-frames", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--log", type=Path, help="also time the frames of this recorded scene")
    args = parser.parse_args()
    grid = GridConfig()
    rng = np.random.default_rng(args.seed)
    frames = [synthetic_frame(rng) for _ in range(args.frames)]
    paired = [(e, o[i], grid) for e, o, i in frames]
    indexed = [(e, o, i, grid) for e, o, i in frames]
    raycast_bev_indexed(*indexed[0])  # JIT compile (or load from cache) outside the timing
    raycast_bev(*paired[0])
    t_indexed = median_ms(raycast_bev_indexed, indexed)
    t_paired = median_ms(raycast_bev, paired)
    t_sampler = median_ms(raycast_bev_sampled, paired[: args.sampler_frames])
    affinity = sorted(os.sched_getaffinity(0))
    load = os.getloadavg()
    print(f"grid {grid.shape} res {grid.resolution} m, 16,384 rays/frame, CPUs {affinity}, "
          f"load avg {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    rows = [("raycast_bev_indexed", t_indexed, len(indexed)), ("raycast_bev (paired)", t_paired,
            len(paired)), ("numpy sampler, res/4", t_sampler, args.sampler_frames)]
    for name, (wall, cpu), frames_run in rows:
        print(f"{name:22s} median {wall:9.3f} ms wall {cpu:9.3f} ms CPU per frame "
              f"({frames_run} frames)")
    print(f"speed-up indexed vs sampler: {t_sampler[0] / t_indexed[0]:.0f}x wall, "
          f"{t_sampler[1] / t_indexed[1]:.0f}x CPU")
    if args.log is not None:
        recorded = [(*frame, grid) for frame in recorded_frames(args.log, args.frames)]
        wall, cpu = median_ms(raycast_bev_indexed, recorded)
        print(f"{'recorded frames':22s} median {wall:9.3f} ms wall {cpu:9.3f} ms CPU per frame "
              f"({len(recorded)} frames of {args.log.name})")


if __name__ == "__main__":
    main()
