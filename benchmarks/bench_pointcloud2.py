"""PointCloud2 decoding speed, and the read_streams throughput it leads to.

Run: ``python benchmarks/bench_pointcloud2.py [--messages 2000] [--frames 300]``

Measures, for clouds of ~10,500 points (the Sonar 3D-15's valid beams per ping):

1. ``decode_pointcloud2`` on messages already deserialised (the point buffer decode alone):
   one message again and again (cache-hot), and n distinct messages (memory-bound, as in a log);
2. CDR deserialisation (rosbags typestore) + decode, from in-memory serialised messages;
3. ``read_streams`` end to end on a synthetic MCAP of RGB (jpeg bytes) + sonar + odometry
   frames: frames per second, including file reading, zstd, CRCs and deserialisation.

Layouts: "xyz" (point_step 12, dense), "xyzi" (16, dense, intensity), "organized"
(256 x 64 grid, 64 % valid, NaN elsewhere).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from uscenes_tools.config import PipelineConfig
from uscenes_tools.records import ImageFrame, PoseSample, SonarScan
from uscenes_tools.rosio import LogWriter, decode_pointcloud2, encode_pointcloud2, read_streams
from uscenes_tools.rosio._ros import MessageBuilder

POINTS = 10_500
T0 = 1_716_815_835_840_639_990


def _layouts(rng: np.random.Generator) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
    xyz = rng.uniform(-10, 10, size=(POINTS, 3)).astype(np.float32)
    grid = np.full((64, 256, 3), np.nan, dtype=np.float32)
    valid = rng.random((64, 256)) < POINTS / (64 * 256)
    grid[valid] = rng.uniform(-10, 10, size=(int(valid.sum()), 3))
    return {"xyz": (xyz, None), "xyzi": (xyz, rng.random(POINTS).astype(np.float32)),
            "organized": (grid, None)}


def _serialized(points: np.ndarray, intensity: np.ndarray | None, n: int) -> list[memoryview]:
    builder = MessageBuilder(2)
    cloud = encode_pointcloud2(points, intensity)
    out = []
    for i in range(n):
        _, msg = builder.pointcloud2("/sonar", T0 + i, "sonar_link", cloud)
        out.append(builder.store.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))
    return out


def _rate(n: int, fn: Callable[[], None], repeats: int = 3) -> float:
    """Best of ``repeats`` runs: items per second."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return n / best


def bench_decode(n: int) -> None:
    store = MessageBuilder(2).store
    rng = np.random.default_rng(0)
    print(f"{'layout':<10} {'points':>7} {'decode, hot':>12} {'decode':>10} {'CDR+decode':>11}"
          "  (msgs/s; 'hot' = one message decoded again and again, in cache)")
    for name, (points, intensity) in _layouts(rng).items():
        raw = _serialized(points, intensity, n)
        msgs = [store.deserialize_cdr(r, "sensor_msgs/msg/PointCloud2") for r in raw]

        def decode(msgs=msgs) -> None:
            for m in msgs:
                decode_pointcloud2(m.fields, m.data, height=m.height, width=m.width,
                                   point_step=m.point_step, row_step=m.row_step,
                                   is_bigendian=m.is_bigendian)

        def decode_hot(m=msgs[0]) -> None:
            for _ in range(n):
                decode_pointcloud2(m.fields, m.data, height=m.height, width=m.width,
                                   point_step=m.point_step, row_step=m.row_step,
                                   is_bigendian=m.is_bigendian)

        def cdr_and_decode(raw=raw) -> None:
            for r in raw:
                m = store.deserialize_cdr(r, "sensor_msgs/msg/PointCloud2")
                decode_pointcloud2(m.fields, m.data, height=m.height, width=m.width,
                                   point_step=m.point_step, row_step=m.row_step,
                                   is_bigendian=m.is_bigendian)

        got, _ = decode_pointcloud2(msgs[0].fields, msgs[0].data, height=msgs[0].height,
                                    width=msgs[0].width, point_step=msgs[0].point_step,
                                    row_step=msgs[0].row_step, is_bigendian=False)
        print(f"{name:<10} {len(got):>7} {_rate(n, decode_hot):>12,.0f} "
              f"{_rate(n, decode):>10,.0f} {_rate(n, cdr_and_decode):>11,.0f}")


def bench_read_streams(frames: int, fmt: str) -> None:
    rng = np.random.default_rng(1)
    cfg = PipelineConfig()
    jpeg = b"\xff\xd8" + rng.integers(0, 256, 60_000, dtype=np.uint8).tobytes()  # ~60 kB frame
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / {"mcap": "bench.mcap", "db3": "bench", "bag": "bench.bag"}[fmt]
        with LogWriter(path, fmt) as writer:  # type: ignore[arg-type]
            for i in range(frames):
                t = T0 + i * 100_000_000
                points = rng.uniform(-10, 10, size=(POINTS, 3)).astype(np.float32)
                writer.write_image(cfg.topics.image,
                                   ImageFrame(t, t, "camera_optical_frame", "jpeg", jpeg), t)
                writer.write_scan(cfg.topics.sonar,
                                  SonarScan(t, t, "sonar_link", points,
                                            rng.random(POINTS).astype(np.float32)), t)
                writer.write_pose(cfg.topics.pose,
                                  PoseSample(t, t, "odom", "base_link", np.zeros(3),
                                             np.array([0, 0, 0, 1.0])), t)
        size = sum(p.stat().st_size for p in ([path] if path.is_file() else path.iterdir()))
        rate = _rate(frames, lambda: read_streams(path, cfg), repeats=2)
        print(f"read_streams {fmt:<5} {frames} frames ({size / 1e6:.0f} MB): {rate:,.0f} "
              "frames/s (image + 10,500-point cloud with intensity + odometry per frame)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=2000)
    parser.add_argument("--frames", type=int, default=300)
    args = parser.parse_args()
    bench_decode(args.messages)
    for fmt in ("mcap", "db3", "bag"):
        bench_read_streams(args.frames, fmt)


if __name__ == "__main__":
    main()
