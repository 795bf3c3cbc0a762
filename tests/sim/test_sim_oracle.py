"""Oracle occupancy against an analytic scene and against the simulated noisy scans."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from uscenes_tools.accumulate import accumulate, frame_seed
from uscenes_tools.config import load_pipeline
from uscenes_tools.errors import FormatError, StageError
from uscenes_tools.geometry import invert_transform
from uscenes_tools.raycast import raycast_bev_indexed
from uscenes_tools.records import SonarScan
from uscenes_tools.sim.faults import StreamTiming
from uscenes_tools.sim.oracle import Oracle, oracle_bev
from uscenes_tools.sim.params import RigParams
from uscenes_tools.sim.sonar import SonarModel, beam_directions, first_returns
from uscenes_tools.sim.truth import SceneTruth, load_truth, save_truth, timing_arrays

from .conftest import Dataset

NS = 1_000_000_000
CFG = load_pipeline("uscenes")
WALL_X = 6.0


def wall_truth(kept: np.ndarray | None = None) -> SceneTruth:
    """A vehicle at rest at the origin, a level sonar, a vertical wall at x = WALL_X."""
    rig = RigParams(sonar_pitch_deg=0.0)
    v = np.array([[WALL_X, -30, -10], [WALL_X, 30, -10], [WALL_X, 30, 10], [WALL_X, -30, 10]],
                 dtype=np.float32)
    stamps = np.arange(0, 4 * NS + 1, NS // 100, dtype=np.int64)
    sonar = np.arange(NS // 10, 4 * NS, NS * 2 // 11, dtype=np.int64)
    dropped = np.flatnonzero(~kept) if kept is not None else np.zeros(0, np.int64)
    empty = np.zeros(0, np.int64)
    streams = {"sonar": StreamTiming(sonar, sonar, sonar + 10_000_000, dropped, empty, empty)}
    arrays = {
        "mesh/vertices": v, "mesh/triangles": np.array([[0, 1, 2], [0, 2, 3]], np.int32),
        "mesh/triangle_structure": np.array([1, 1], np.int32),
        "trajectory/stamps_ns": stamps,
        "trajectory/T_world_base": np.tile(np.eye(4), (stamps.size, 1, 1)),
        "extrinsics/T_base_sonar": rig.T_base_sonar(),
        "extrinsics/T_base_camera_link": rig.T_base_camera_link(),
        "extrinsics/T_camera_link_optical": rig.T_camera_link_optical(),
        **timing_arrays(streams),
    }
    return SceneTruth({"scene": "wall", "sonar_model": SonarModel().to_dict()}, arrays)


def test_oracle_of_a_wall_is_analytic() -> None:
    truth = wall_truth()
    oracle = Oracle(truth)
    cloud = oracle.cloud(2 * NS, CFG)
    sonar_x = RigParams().sonar_xyz[0]
    np.testing.assert_allclose(cloud.points[:, 0], WALL_X - sonar_x, atol=1e-4)
    assert cloud.points.shape[0] == CFG.accumulate.max_scans * 64 * 256  # every beam returns
    assert cloud.origins.shape == (CFG.accumulate.max_scans, 3)
    np.testing.assert_allclose(cloud.origins, 0.0, atol=1e-6)  # the vehicle does not move
    grid = oracle.bev(2 * NS, CFG)
    g = CFG.grid
    wall_row = int((WALL_X - sonar_x - g.x_min) / g.resolution)
    rows, cols = np.nonzero(grid.occupied)
    assert set(rows.tolist()) == {wall_row}
    y = g.y_min + (cols + 0.5) * g.resolution
    half_width = (WALL_X - sonar_x) * np.tan(np.deg2rad(45.0))  # the 90 deg fan
    assert y.min() < -half_width + 0.2 and y.max() > half_width - 0.2
    free_rows, free_cols = np.nonzero(grid.free)
    assert free_rows.max() == wall_row - 1  # up to the wall; its own cells are occupied
    free_y = g.y_min + (free_cols + 0.5) * g.resolution
    free_x = g.x_min + (free_rows + 0.5) * g.resolution
    assert (np.abs(free_y) <= free_x * np.tan(np.deg2rad(45.0)) + 0.15).all()  # inside the fan


def test_oracle_window_is_nearest_first_and_respects_drops() -> None:
    truth = wall_truth()
    stamp = 2 * NS
    times = Oracle(truth).window_scans(stamp, CFG)
    assert times.size == CFG.accumulate.max_scans
    assert (np.diff(np.abs(times - stamp)) >= 0).all()
    kept = np.ones(truth.sonar_true_ns.size, dtype=bool)
    kept[np.argmin(np.abs(truth.sonar_true_ns - stamp))] = False
    dropped_truth = wall_truth(kept)
    assert np.argmin(np.abs(truth.sonar_true_ns - stamp)) not in np.searchsorted(
        truth.sonar_true_ns, Oracle(dropped_truth).window_scans(stamp, CFG))
    every = Oracle(dropped_truth).window_scans(stamp, CFG, recorded_only=False)
    np.testing.assert_array_equal(every, times)


def test_oracle_outside_any_scan_window_says_so() -> None:
    with pytest.raises(StageError, match="no sonar scan in the window"):
        oracle_bev(wall_truth(), 60 * NS, CFG)


def test_truth_files_round_trip_byte_stably(tmp_path: Path) -> None:
    truth = wall_truth()
    save_truth(tmp_path / "a.truth.npz", truth)
    save_truth(tmp_path / "b.truth.npz", truth)
    assert (tmp_path / "a.truth.npz").read_bytes() == (tmp_path / "b.truth.npz").read_bytes()
    back = load_truth(tmp_path / "a.truth.npz")
    assert back.meta["scene"] == "wall"
    for name, value in truth.arrays.items():
        np.testing.assert_array_equal(back.arrays[name], value)
    assert np.load(tmp_path / "a.truth.npz")["mesh/vertices"].shape == (4, 3)  # plain numpy
    (tmp_path / "bad.truth.npz").write_bytes(b"not a zip")
    with pytest.raises(FormatError, match="not a simulator truth file"):
        load_truth(tmp_path / "bad.truth.npz")


def test_true_pose_is_exact_at_sensor_stamps(mcap_dataset: Dataset) -> None:
    truth = mcap_dataset.truth
    stamps = truth.arrays["trajectory/stamps_ns"]
    assert np.isin(truth.sonar_true_ns, stamps).all()
    assert np.isin(truth.camera_stamps_ns, stamps).all()
    poses = truth.T_world_base_at(truth.sonar_true_ns)
    index = np.searchsorted(stamps, truth.sonar_true_ns)
    np.testing.assert_array_equal(poses, truth.arrays["trajectory/T_world_base"][index])


def test_noisy_scans_agree_with_the_oracle(mcap_dataset: Dataset) -> None:
    """The recorded scans at the true poses give nearly the oracle's occupancy."""
    truth = mcap_dataset.truth
    oracle = Oracle(truth)
    stamp = int(truth.camera_stamps_ns[truth.camera_stamps_ns.size // 2])
    expected = oracle.bev(stamp, CFG)
    # Scans re-made from the truth with noise and random dropouts, through the builder's
    # own accumulation and ray casting.
    times = oracle.window_scans(stamp, CFG)
    T_ref_world = invert_transform(oracle.T_world_ref(stamp))
    rng = np.random.default_rng(0)
    scans, transforms = [], []
    for t_ns, T_world_sonar in zip(times, truth.T_world_sonar_at(times), strict=True):
        t, _, _ = first_returns(oracle.caster, T_world_sonar, 15.0)
        keep = np.isfinite(t) & (rng.random(t.shape) < 0.65)  # dropouts
        points = beam_directions()[keep] * (t[keep] + rng.normal(0, 0.01, keep.sum()))[:, None]
        scans.append(SonarScan(int(t_ns), int(t_ns), "sonar_link", points.astype(np.float32)))
        transforms.append(T_ref_world @ T_world_sonar)
    seed = frame_seed(4, "scene_000", 0, stamp)
    cloud = accumulate(scans, transforms, stamp, CFG.accumulate, seed)
    got = raycast_bev_indexed(cloud.points[:, :2], cloud.origins[:, :2], cloud.scan_index, CFG.grid)
    inter = (got.occupied & expected.occupied).sum()
    union = (got.occupied | expected.occupied).sum()
    assert union > 100 and inter / union > 0.5
    assert got.observed.sum() <= expected.observed.sum() * 1.05
