"""build-targets end to end on small logs written with the project's LogWriter.

``write_wall_scene`` writes a scene whose truth is known in closed form: an ROV moving along
x (slowly turning) in front of a vertical wall at ``x_world = WALL_X``; every sonar beam's
first return is its intersection with the wall. The targets must put occupied cells on the
wall line and free cells only in front of it, for every format the reader supports.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr
from scipy.spatial.transform import Rotation

from uscenes_tools import store
from uscenes_tools.build import EmptySessionError, build_session, discover_scenes
from uscenes_tools.config import load_pipeline
from uscenes_tools.errors import ConfigError, FormatError
from uscenes_tools.geometry import make_transform, rpy_to_quat
from uscenes_tools.records import CameraInfo, ImageFrame, PoseSample, SonarScan, Transform
from uscenes_tools.rosio.writer import LogWriter
from uscenes_tools.validate import validate_session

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


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("build")
    write_session(root / "raw")
    build_session(4, root / "raw", root / "out", CFG, workers=1)
    return root, root / "out" / "session_04"


def test_session_is_complete_valid_and_opens_without_project_code(built: tuple[Path, Path]) -> None:
    _, session_dir = built
    assert (session_dir / store.SUCCESS_NAME).is_file() and not (session_dir / ".parts").exists()
    report = validate_session(session_dir)
    assert report.ok, report.problems
    group = zarr.open_group(session_dir / "targets.zarr", mode="r")
    index = pq.read_table(session_dir / "frames.parquet")
    assert index.num_rows == 80  # 2 scenes x 40 RGB frames, written or dropped
    assert group["grid"].shape[0] == group.attrs["num_frames"] == (index.column("row").to_numpy() >= 0).sum()
    assert group.attrs["scenes"] == ["scene_000", "scene_001"]
    inputs = group.attrs["provenance"]["inputs"]
    assert [Path(i["path"]).name for i in inputs] == ["scene_000.mcap", "scene_001.mcap"]
    assert all(len(i["sha256"]) == 64 and i["size"] > 0 for i in inputs)


def test_frames_before_the_window_fills_and_after_poses_are_handled(built: tuple[Path, Path]) -> None:
    reader = store.TargetsReader(built[1])
    reasons = reader.index_all.column("drop_reason").to_pylist()
    # Poses run to 4.0 s, images to 3.9 s, every frame has a scan 30 ms away: nothing drops.
    assert reasons.count(None) == 80
    scans_used = reader.index.column("scans_used").to_numpy()
    assert scans_used.min() >= 4 and scans_used.max() <= CFG.accumulate.max_scans
    assert set(reader.index.column("points_after").to_pylist()) == {2048}
    residual = reader.index.column("sonar_residual_ns").to_numpy()
    assert np.all(residual == 30 * MS)


def test_targets_match_the_wall(built: tuple[Path, Path]) -> None:
    """Occupied cells on the wall line, free cells in front of it, in every frame."""
    reader = store.TargetsReader(built[1])
    g = reader.grid
    ii, jj = np.meshgrid(np.arange(g.shape[0]), np.arange(g.shape[1]), indexing="ij")
    centres = np.stack([g.x_min + (ii + 0.5) * g.resolution, g.y_min + (jj + 0.5) * g.resolution,
                        np.zeros_like(ii, float), np.ones_like(ii, float)], axis=-1)
    half_diagonal = g.resolution * np.sqrt(0.5)
    for i in range(0, len(reader), 7):
        grid, observed, visible = reader.targets(i)
        x_world = centres @ reader.T_world_ref[i][0]  # world x of every cell centre
        occupied, free = grid == 2, grid == 1
        assert occupied.sum() > 30
        assert np.all(np.abs(x_world[occupied] - WALL_X) <= half_diagonal + 1e-6)
        assert np.all(x_world[free] < WALL_X + half_diagonal)
        assert free.sum() > 10 * occupied.sum()  # the wedge in front of the wall is seen
        assert np.array_equal(observed, grid > 0)
        assert visible.any() and not np.any(visible & ~reader.sector)


def test_rerun_is_a_no_op_and_rebuild_is_identical(built: tuple[Path, Path], tmp_path: Path) -> None:
    root, session_dir = built
    again = build_session(4, root / "raw", root / "out", CFG, workers=1)
    assert again.up_to_date and again.frames_written == 80
    other = build_session(4, root / "raw", tmp_path, CFG, workers=2)  # parallel, elsewhere
    assert not other.up_to_date and other.frames_written == 80
    assert_same_arrays(session_dir, tmp_path / "session_04")


def assert_same_arrays(a: Path, b: Path) -> None:
    ga, gb = (zarr.open_group(p / "targets.zarr", mode="r") for p in (a, b))
    names = sorted(k for k, _ in ga.arrays())
    assert names == sorted(k for k, _ in gb.arrays())
    for name in names:
        np.testing.assert_array_equal(ga[name][...], gb[name][...], err_msg=name)
    ta, tb = (pq.read_table(p / "frames.parquet") for p in (a, b))
    assert ta.equals(tb)


def test_parts_are_reused_across_store_settings_not_definitions(tmp_path: Path) -> None:
    from uscenes_tools.build import SceneJob, build_scene

    write_session(tmp_path / "raw", scenes=2)
    parts = tmp_path / "out" / "session_04" / ".parts"
    parts.mkdir(parents=True)
    for scene in discover_scenes(tmp_path / "raw", 4):  # what an interrupted build leaves
        build_scene(SceneJob(4, scene, CFG, parts))
    other_shards = load_pipeline("uscenes", [*OVERRIDES[:-1], "store.frames_per_shard=8"])
    summary = build_session(4, tmp_path / "raw", tmp_path / "out", other_shards, workers=1)
    assert summary.scenes_reused == 2 and summary.frames_written == 80
    assert zarr.open_group(tmp_path / "out" / "session_04" / "targets.zarr", mode="r")["grid"].shards[0] == 8
    parts.mkdir()
    build_scene(SceneJob(4, discover_scenes(tmp_path / "raw", 4)[0], CFG, parts))
    other_window = load_pipeline("uscenes", [*OVERRIDES, "time.window_after_ms=500"])
    assert build_session(4, tmp_path / "raw", tmp_path / "out", other_window, workers=1).scenes_reused == 0


def test_changed_definition_rebuilds(built: tuple[Path, Path], tmp_path: Path) -> None:
    root, _ = built
    cfg = load_pipeline("uscenes", [*OVERRIDES, "time.sonar_tolerance_ms=20"])
    with pytest.raises(EmptySessionError) as info:  # nothing written: never marked complete
        build_session(4, root / "raw", tmp_path, cfg, workers=1)
    assert info.value.summary.dropped == {"no_sonar_in_tolerance": 80}
    assert not (tmp_path / "session_04" / store.SUCCESS_NAME).exists()


@pytest.mark.parametrize("fmt", ["bag", "db3"])
def test_every_log_format_gives_the_same_targets(built: tuple[Path, Path], tmp_path: Path, fmt: str) -> None:
    write_session(tmp_path / "raw", fmt=fmt)
    build_session(4, tmp_path / "raw", tmp_path / "out", CFG, workers=1)
    assert_same_arrays(built[1], tmp_path / "out" / "session_04")


def test_injected_clock_offset_is_corrected_and_reported(tmp_path: Path) -> None:
    write_session(tmp_path / "raw", scenes=1, faults=Faults(sonar_clock_offset_ns=3_000 * MS))
    summary = build_session(4, tmp_path / "raw", tmp_path / "out", CFG, workers=1)
    assert summary.frames_written == 40 and len(summary.clock_corrections) == 1
    reader = store.TargetsReader(tmp_path / "out" / "session_04")
    sonar = next(c for c in reader.attrs["clocks"] if c["topic"] == CFG.topics.sonar)
    # True latency 40 ms, assumed 50 ms: corrected scans sit 10 ms early -> residual 20 ms.
    assert sonar["corrected"] and sonar["offset_ns"] == 3_000 * MS + 40 * MS - 50 * MS
    assert set(reader.index.column("sonar_residual_ns").to_pylist()) == {20 * MS}
    assert all(f"clock_corrected:{CFG.topics.sonar}" in f for f in reader.index.column("flags").to_pylist())


def test_unknown_session_and_missing_raw_dir(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"no raw logs for session 5: .*session_05 does not exist"):
        build_session(5, tmp_path, tmp_path / "out", CFG)
    (tmp_path / "session_05").mkdir()
    with pytest.raises(ConfigError, match="no logs"):
        discover_scenes(tmp_path, 5)


def test_reader_refuses_a_session_being_rebuilt(built: tuple[Path, Path], tmp_path: Path) -> None:
    import shutil

    copy = tmp_path / "session_04"
    shutil.copytree(built[1], copy)
    marker = json.loads((copy / store.SUCCESS_NAME).read_text())
    assert marker["num_frames"] == 80
    (copy / store.SUCCESS_NAME).unlink()
    with pytest.raises(FormatError, match="incomplete session"):
        store.TargetsReader(copy)


@pytest.mark.slow
@pytest.mark.parametrize("kill_when", ["first_part", "store_shards"])
def test_sigkill_then_rerun_equals_an_uninterrupted_build(built: tuple[Path, Path], tmp_path: Path,
                                                         kill_when: str) -> None:
    """A build killed with SIGKILL (after a scene part, or once the store being merged has
    shards) resumes to the same arrays as the uninterrupted ``built`` session, and is never
    visible as complete before."""
    import subprocess
    import sys
    import time

    root, reference = built
    out = tmp_path / "out"
    session_dir = out / "session_04"
    command = [sys.executable, "-m", "uscenes_tools.cli", "build-targets", "--session", "4",
               "--raw-root", str(root / "raw"), "--out", str(out), "--workers", "1"]
    command += [arg for item in OVERRIDES for arg in ("--set", item)]
    watch = {"first_part": lambda: any((session_dir / ".parts").glob("*.json")),
             "store_shards": lambda: (session_dir / ".targets.zarr.tmp" / "grid" / "c").exists()}[kill_when]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not watch() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.002)
    process.kill()
    assert process.wait() == -9, "the build finished before it could be killed"
    assert not (session_dir / store.SUCCESS_NAME).exists()
    with pytest.raises(FormatError):
        store.TargetsReader(session_dir)
    summary = build_session(4, root / "raw", out, CFG, workers=1)
    assert summary.scenes_reused >= 1
    assert_same_arrays(reference, session_dir)
    assert validate_session(session_dir).ok


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory):
    """One simulated scene (8 s, small images, default faults) built with the default pipeline."""
    from uscenes_tools.sim.params import SynthParams
    from uscenes_tools.sim.recording import write_recording
    from uscenes_tools.sim.scene import SceneSpec, simulate_scene

    root = tmp_path_factory.mktemp("sim")
    cfg = load_pipeline("uscenes")
    params = SynthParams(sessions=(4,), scenes_per_session=1, seconds=8.0, width=160, height=90)
    scene = simulate_scene(SceneSpec(4, 0), params, cfg)
    raw = root / "raw" / "session_04"
    raw.mkdir(parents=True)
    write_recording(scene.recording, raw / "scene_000.mcap", "mcap")
    build_session(4, root / "raw", root / "out", cfg, workers=1)
    return store.TargetsReader(root / "out" / "session_04"), scene.truth, cfg


def _structure_cells(oracle, truth, stamp_ns: int, cfg) -> np.ndarray:
    """(X, Y) bool: cells holding an exact return (true pose, every beam) on a structure."""
    from uscenes_tools.geometry import invert_transform, transform_points
    from uscenes_tools.raycast import cell_coordinates
    from uscenes_tools.sim.sonar import beam_directions, first_returns

    X, Y = cfg.grid.shape
    cells = np.zeros((X, Y), bool)
    T_ref_world = invert_transform(oracle.T_world_ref(stamp_ns))
    for T_world_sonar in truth.T_world_sonar_at(oracle.window_scans(stamp_ns, cfg)):
        t, triangle, _ = first_returns(oracle.caster, T_world_sonar, oracle.range_max)
        hit = np.isfinite(t) & (truth.triangle_structure[np.maximum(triangle, 0)] > 0)
        points = transform_points(T_ref_world @ T_world_sonar, beam_directions()[hit] * t[hit, None])
        ij = np.floor(cell_coordinates(points[:, :2], cfg.grid)).astype(int)
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < X) & (ij[:, 1] >= 0) & (ij[:, 1] < Y)
        cells[ij[inside, 0], ij[inside, 1]] = True
    return cells


def test_targets_agree_with_the_oracle(simulated) -> None:
    """Targets of a simulated scene against the simulator's oracle for the same scans.

    The oracle is the builder's definition with everything imperfect removed (true poses, all
    16,384 beams of each scan, no noise or dropouts, no subsampling); it is given the scans the
    builder used (``max_scans`` = ``scans_used``). Measured on this scene: occupied IoU
    0.53-0.58, 88-90 % of occupied cells within one cell of an oracle-occupied one (98 % before
    the strongest-echo sonar of issue 14), 5-6 % of free cells holding a true structure return. The thresholds leave room for the differences that
    are the data's, not the builder's: subsampling keeps about half of two scans' returns (a
    sparsely hit seabed ring at long range becomes free), range noise and DVL drift move returns
    by up to a cell.
    """
    from scipy.ndimage import binary_dilation

    from uscenes_tools.sim.oracle import Oracle

    reader, truth, cfg = simulated
    oracle = Oracle(truth)
    assert len(reader) >= 80  # 8 s at 12 Hz, minus the injected drops
    scans_used = reader.index.column("scans_used").to_numpy()
    for i in range(0, len(reader), 12):
        grid, _, _ = reader.targets(i)
        stamp = int(reader.stamp_ns[i])
        matched = dataclasses.replace(cfg, accumulate=dataclasses.replace(cfg.accumulate,
                                                                         max_scans=int(scans_used[i])))
        truth_bev = oracle.bev(stamp, matched)
        occupied, free = grid == 2, grid == 1
        iou = (occupied & truth_bev.occupied).sum() / (occupied | truth_bev.occupied).sum()
        near_truth = (occupied & binary_dilation(truth_bev.occupied)).sum() / occupied.sum()
        structure = _structure_cells(oracle, truth, stamp, matched)
        assert iou > 0.45, f"frame {i}: occupied IoU {iou:.3f}"
        # The simulated 3D-15 reports the strongest echo (issue 14): a side-lobe echo in front
        # of a surface puts an occupied cell in open water, as the real device does (6 % of
        # its beams lie > 0.3 m in front of their 7 x 7 median). Measured: 0.875-0.904.
        assert near_truth > 0.82, f"frame {i}: {near_truth:.3f} of occupied cells near the truth"
        assert (free & structure).sum() / free.sum() < 0.10, f"frame {i}: free cells on structures"
