"""Accumulation speed: a window of sonar scans -> 16,384 points in the reference frame.

Realistic sizes: 5 scans of ~10,000 valid returns each (the real recording has 10,037-10,976 of
16,384 beams), poses of a moving vehicle, default ``AccumulateConfig`` (no filters), and once
with the radius outlier filter on (0.3 m, 2 neighbours).

    taskset -c 0 .venv/bin/python benchmarks/bench_accumulate.py [--frames 100]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np
from scipy.spatial.transform import Rotation

from uscenes_tools.accumulate import accumulate, frame_seed
from uscenes_tools.config import AccumulateConfig
from uscenes_tools.records import SonarScan


def synthetic_window(rng: np.random.Generator, ref_ns: int, num_scans: int = 5):
    """Scans every 167 ms around ref_ns, ~10,000 returns each, and their T_ref_sonar."""
    scans, transforms = [], []
    for k in range(num_scans):
        stamp = ref_ns + (k - num_scans // 2) * 166_666_667
        count = int(rng.integers(10_000, 11_000))
        points = rng.uniform([0.5, -6.0, -2.0], [12.0, 6.0, 2.0], size=(count, 3)).astype(np.float32)
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("z", 2.0 * k, degrees=True).as_matrix()
        T[:3, 3] = (0.1 * k, 0.02 * k, 0.0)
        scans.append(SonarScan(stamp_ns=stamp, log_time_ns=stamp, frame_id="sonar_link",
                               points=points))
        transforms.append(T)
    return scans, transforms


def median_ms(cfg: AccumulateConfig, windows) -> tuple[float, float]:
    wall, cpu = [], []
    for frame, (ref_ns, scans, transforms) in enumerate(windows):
        w0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        accumulate(scans, transforms, ref_ns, cfg, frame_seed(4, "bench", frame, ref_ns))
        cpu.append(time.thread_time_ns() - c0)
        wall.append(time.perf_counter_ns() - w0)
    return 1e-6 * float(np.median(wall)), 1e-6 * float(np.median(cpu))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    parser.add_argument("--frames", type=int, default=100)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    windows = []
    for frame in range(args.frames):
        ref_ns = 1_716_815_835_840_639_990 + frame * 100_000_000
        windows.append((ref_ns, *synthetic_window(rng, ref_ns)))
    load = os.getloadavg()
    print(f"5 scans x ~10,500 returns -> 16,384 points, CPUs {sorted(os.sched_getaffinity(0))}, "
          f"load avg {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    plain = AccumulateConfig()
    filtered = dataclasses.replace(plain, outlier_radius=0.3, outlier_min_neighbours=2)
    for name, cfg in (("default", plain), ("radius outlier filter", filtered)):
        wall, cpu = median_ms(cfg, windows)
        print(f"accumulate, {name:22s} median {wall:8.3f} ms wall {cpu:8.3f} ms CPU per frame")


if __name__ == "__main__":
    main()
