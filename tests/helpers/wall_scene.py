"""A scene whose truth is known in closed form, for the build's tests.

``write_wall_scene`` writes an ROV moving along x (slowly turning) in front of a vertical wall
at ``x_world = WALL_X``; every sonar beam's first return is its intersection with the wall.
The targets must put occupied cells on the wall line and free cells only in front of it.
Tests import it as ``helpers.wall_scene`` (``tests/`` is on pytest's ``pythonpath``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import zarr
from scipy.spatial.transform import Rotation

from uscenes_tools.build import build_session
from uscenes_tools.config import load_pipeline
from uscenes_tools.geometry import make_transform, rpy_to_quat
from uscenes_tools.records import CameraInfo, ImageFrame, PoseSample, SonarScan, Transform
from uscenes_tools.rosio.writer import LogWriter

T0 = 1_700_000_000_000_000_000
MS = 1_000_000
WALL_X = 7.0
SPEED, YAW_RATE = 0.3, 0.05  # m/s along x, rad/s
# Small clouds keep the tests fast: 8 scans x 512 beams are accumulated into 2048 points.
OVERRIDES = ["accumulate.num_points=2048", "accumulate.min_points=512", "qa.min_points_warn=1024",
             "store.frames_per_shard=16"]
CFG = load_pipeline("uscenes", OVERRIDES)
T_BASE_SONAR = make_transform(np.array([0.3, 0.0, -0.1]), rpy_to_quat(np.pi, 0, 0))
STATICS = [Transform(0, "base_link", "sonar_link", np.array([0.3, 0.0, -0.1]), rpy_to_quat(np.pi, 0, 0)),
           Transform(0, "base_link", "camera_optical_frame", np.array([0.35, 0.0, 0.0]),
                     rpy_to_quat(-np.pi / 2, 0, -np.pi / 2))]
CAMERA = CameraInfo(T0, "camera_optical_frame", 64, 36,
                    np.array([[30.0, 0, 32], [0, 30, 18], [0, 0, 1]]), np.zeros(5))


def T_world_base(t_ns: int) -> np.ndarray:
    dt = (t_ns - T0) / 1e9
    return make_transform(np.array([SPEED * dt, 0.0, 0.0]), Rotation.from_euler("z", YAW_RATE * dt).as_quat())


def wall_points(t_ns: int, rng: np.random.Generator, beams: int = 512) -> np.ndarray:
    """(beams, 3) float32 first returns on the wall, in the sonar frame (driver axes)."""
    az = rng.uniform(-np.radians(45), np.radians(45), beams)
    el = rng.uniform(-np.radians(20), np.radians(20), beams)
    d_sonar = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    T_world_sonar = T_world_base(t_ns) @ T_BASE_SONAR
    d_world = d_sonar @ T_world_sonar[:3, :3].T
    s = (WALL_X - T_world_sonar[0, 3]) / d_world[:, 0]
    return (d_sonar * s[:, None]).astype(np.float32)


def _jpeg(seed: int) -> bytes:
    image = np.random.default_rng(seed).integers(0, 255, (36, 64, 3), dtype=np.uint8)
    return cv2.imencode(".jpg", image)[1].tobytes()


@dataclasses.dataclass
class Faults:
    """What to break in a written scene (all off: a clean scene)."""

    sonar_clock_offset_ns: int = 0
    nan_scans: tuple[int, ...] = ()  # scan indices whose cloud is all NaN
    empty_scans: tuple[int, ...] = ()
    bad_jpeg_frames: tuple[int, ...] = ()
    swap_image_stamps: tuple[int, ...] = ()  # frame k and k+1 arrive in the wrong order
    no_tf_static: bool = False
    drop_topics: tuple[str, ...] = ()
    image_as_raw: bool = False  # publish sensor_msgs/Image where CompressedImage is expected


def write_wall_scene(path: Path, fmt: str = "mcap", seconds: float = 4.0, seed: int = 0,
                     faults: Faults | None = None, **writer_options: bool) -> Path:
    """A scene log: 10 Hz images and scans, 50 Hz odometry, /tf_static, camera info."""
    faults = faults or Faults()
    rng = np.random.default_rng(seed)
    t = CFG.topics
    with LogWriter(path, fmt, **writer_options) as writer:  # type: ignore[arg-type]
        if not faults.no_tf_static:
            writer.write_tf(t.tf_static, STATICS, T0)
        if t.camera_info not in faults.drop_topics:
            writer.write_camera_info(t.camera_info, CAMERA, T0)
        _write_poses(writer, seconds)
        if t.sonar not in faults.drop_topics:
            _write_scans(writer, seconds, rng, faults)
        _write_images(writer, seconds, faults, seed)
    return path


def _write_poses(writer: LogWriter, seconds: float) -> None:
    for k in range(int(seconds * 50) + 1):
        stamp = T0 + k * 20 * MS
        T = T_world_base(stamp)
        pose = PoseSample(stamp, stamp + 5 * MS, "odom", "base_link", T[:3, 3],
                          Rotation.from_matrix(T[:3, :3]).as_quat())
        writer.write_pose(CFG.topics.pose, pose, stamp + 5 * MS)


def _write_scans(writer: LogWriter, seconds: float, rng: np.random.Generator, faults: Faults) -> None:
    for k in range(int(seconds * 10)):
        truth = T0 + 30 * MS + k * 100 * MS
        points = wall_points(truth, rng)
        if k in faults.empty_scans:
            points = points[:0]
        scan = SonarScan(truth - faults.sonar_clock_offset_ns, 0, "sonar_link", points)
        if k in faults.nan_scans:  # an organized cloud (as the driver sends) with no return
            writer.write_scan(CFG.topics.sonar, scan, truth + 40 * MS,
                              organized_points=np.full((16, 32, 3), np.nan, np.float32))
            continue
        writer.write_scan(CFG.topics.sonar, scan, truth + 40 * MS)


def _write_images(writer: LogWriter, seconds: float, faults: Faults, seed: int) -> None:
    n = int(seconds * 10)
    stamps = [T0 + k * 100 * MS for k in range(n)]
    for k in faults.swap_image_stamps:
        stamps[k], stamps[k + 1] = stamps[k + 1], stamps[k]
    for k, stamp in enumerate(stamps):
        log_time = T0 + k * 100 * MS + 15 * MS
        if faults.image_as_raw:
            image = ImageFrame(stamp, log_time, "camera_optical_frame", "rgb8", bytes(64 * 36 * 3), 64, 36)
            writer.write_image("/camera/image_raw/compressed", image, log_time)
            continue
        data = b"\xff\xd8 corrupted" if k in faults.bad_jpeg_frames else _jpeg(seed * 1000 + k)
        writer.write_image(CFG.topics.image, ImageFrame(stamp, log_time, "camera_optical_frame", "jpeg", data),
                           log_time)


def write_session(raw_root: Path, session: int = 4, scenes: int = 2, fmt: str = "mcap", **kw) -> Path:
    directory = raw_root / f"session_{session:02d}"
    directory.mkdir(parents=True, exist_ok=True)
    suffix = {"mcap": ".mcap", "bag": ".bag", "db3": ""}[fmt]
    for k in range(scenes):
        write_wall_scene(directory / f"scene_{k:03d}{suffix}", fmt, seed=k, **kw)
    return directory


def write_and_build(root: Path, out: str = "out") -> Path:
    """``root/raw``: two clean scenes of session 4; ``root/<out>/session_04``: their complete
    build (the reference that the fault tests damage, copy or race against). Returns it."""
    write_session(root / "raw", scenes=2)
    return build_session(4, root / "raw", root / out, CFG, workers=1).out_dir


def assert_same_arrays(a: Path, b: Path) -> None:
    ga, gb = (zarr.open_group(p / "targets.zarr", mode="r") for p in (a, b))
    names = sorted(k for k, _ in ga.arrays())
    assert names == sorted(k for k, _ in gb.arrays())
    for name in names:
        np.testing.assert_array_equal(ga[name][...], gb[name][...], err_msg=name)
    ta, tb = (pq.read_table(p / "frames.parquet") for p in (a, b))
    assert ta.equals(tb)
