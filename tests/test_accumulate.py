"""Accumulation against known geometry: a wall seen by a moving, rolling sonar; nearest-first
selection, exact subsample size, determinism, filters, and bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from uscenes_tools.accumulate import accumulate, frame_seed, nearest_first
from uscenes_tools.config import AccumulateConfig
from uscenes_tools.errors import ConfigError, StageError
from uscenes_tools.geometry import flu_reference_rotation, invert_transform, transform_points
from uscenes_tools.records import SonarScan

MS = 1_000_000
T0 = 1_716_815_835_840_639_990  # the real recording's first stamp, as a realistic epoch
WALL_X = 8.0  # the wall is the world plane x = 8 m
# Sonar on the vehicle: 0.4 m ahead, 0.1 m below, driver axes x fwd / y right / z down.
T_BASE_SONAR = np.eye(4)
T_BASE_SONAR[:3, :3] = Rotation.from_euler("x", 180, degrees=True).as_matrix()
T_BASE_SONAR[:3, 3] = (0.4, 0.0, -0.1)


def _T_world_base(t_s: float) -> np.ndarray:
    """The vehicle drives towards the wall and sideways while yawing and pitching a little."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [2.0 * t_s, 3.0 * np.sin(t_s), 10.0 * t_s],
                                    degrees=True).as_matrix()
    T[:3, 3] = (0.5 * t_s, 0.3 * t_s, -1.0)
    return T


def _T_world_sonar(stamp_ns: int) -> np.ndarray:
    return _T_world_base((stamp_ns - T0) / 1e9) @ T_BASE_SONAR


def _wall_scan(stamp_ns: int, rng: np.random.Generator, count: int = 6000) -> SonarScan:
    """``count`` points of the wall, expressed in the sonar frame at ``stamp_ns`` (float32)."""
    wall = np.column_stack([np.full(count, WALL_X), rng.uniform(-3, 3, count), rng.uniform(-3, 1, count)])
    points = transform_points(invert_transform(_T_world_sonar(stamp_ns)), wall).astype(np.float32)
    return SonarScan(stamp_ns=stamp_ns, log_time_ns=stamp_ns, frame_id="sonar_link", points=points)


def _T_world_ref(ref_ns: int) -> np.ndarray:
    """The reference frame: the sonar frame at the RGB stamp, turned into REP-103 axes."""
    return _T_world_sonar(ref_ns) @ flu_reference_rotation(T_BASE_SONAR)


def _window(offsets_ms, count: int = 6000, seed: int = 0):
    rng = np.random.default_rng(seed)
    scans = [_wall_scan(T0 + int(o * MS), rng, count) for o in offsets_ms]
    T_ref_world = invert_transform(_T_world_ref(T0))
    return scans, [T_ref_world @ _T_world_sonar(s.stamp_ns) for s in scans]


def test_points_of_a_moving_sensor_land_on_the_wall() -> None:
    scans, transforms = _window([-300, -100, 100, 250, 600])
    cloud = accumulate(scans, transforms, T0, AccumulateConfig(), seed=1)
    T_world_ref = _T_world_ref(T0)
    world = transform_points(T_world_ref, cloud.points.astype(np.float64))
    np.testing.assert_allclose(world[:, 0], WALL_X, atol=2e-5)  # float32 points at ~8 m
    assert T_world_ref[2, 2] > 0.99  # the reference z axis points up (REP-103)
    assert np.median(cloud.points[:, 0]) > 6.0  # and x forward, towards the wall
    # Each point keeps its scan: back in that scan's sonar frame it is one of the scan's points.
    for s, k in enumerate(_used(cloud, scans)):
        mine = cloud.scan_index == s
        back = transform_points(invert_transform(transforms[k]), cloud.points[mine].astype(np.float64))
        distance, _ = cKDTree(scans[k].points.astype(np.float64)).query(back)
        assert mine.any() and distance.max() < 2e-5
        np.testing.assert_allclose(cloud.origins[s], transforms[k][:3, 3], atol=1e-6)


def _used(cloud, scans) -> list[int]:
    """Index into ``scans`` of each scan the cloud used, in the cloud's order."""
    by_stamp = {s.stamp_ns: k for k, s in enumerate(scans)}
    return [by_stamp[int(t)] for t in cloud.scan_stamps_ns]


def test_nearest_scans_first_until_the_point_budget() -> None:
    scans, transforms = _window([-300, -100, 100, 250, 600])
    cloud = accumulate(scans, transforms, T0, AccumulateConfig(), seed=1)
    # |dt| 100 (tie: the earlier first), 100, 250 ms give 18,000 >= 16,384 points.
    assert list(cloud.scan_stamps_ns - T0) == [-100 * MS, 100 * MS, 250 * MS]
    assert cloud.points.shape == (16384, 3) and cloud.points.dtype == np.float32
    assert cloud.scan_index.dtype == np.int16 and cloud.scan_index.shape == (16384,)
    assert cloud.origins.shape == (3, 3) and cloud.origins.dtype == np.float32
    assert (cloud.points_before, cloud.points_after) == (18000, 16384)
    assert np.all(np.diff(cloud.scan_index) >= 0)  # sorted subsample: nearest scan first
    assert nearest_first([T0 + 5, T0 - 5, T0, T0 + 5], T0) == [2, 1, 0, 3]


def test_max_scans_caps_the_window() -> None:
    scans, transforms = _window([-300, -100, 100, 250, 600])
    cfg = dataclasses.replace(AccumulateConfig(), max_scans=2)
    cloud = accumulate(scans, transforms, T0, cfg, seed=1)
    assert cloud.num_scans == 2 and cloud.points_before == cloud.points_after == 12000


def test_subsample_is_deterministic_per_seed() -> None:
    scans, transforms = _window([-100, 100, 250])
    cfg = AccumulateConfig()
    a = accumulate(scans, transforms, T0, cfg, seed=frame_seed(4, "scene_000", 7, T0))
    b = accumulate(scans, transforms, T0, cfg, seed=frame_seed(4, "scene_000", 7, T0))
    c = accumulate(scans, transforms, T0, cfg, seed=frame_seed(4, "scene_000", 8, T0))
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.scan_index, b.scan_index)
    assert not np.array_equal(a.points, c.points)
    shared = {tuple(p) for p in a.points.tolist()} & {tuple(p) for p in c.points.tolist()}
    assert 0.7 * 16384 < len(shared) < 0.99 * 16384  # two draws of 16,384 from 18,000


def test_fewer_points_than_wanted_keeps_all_in_order() -> None:
    scans, transforms = _window([50, -20], count=3000)
    cloud = accumulate(scans, transforms, T0, AccumulateConfig(), seed=3)
    assert (cloud.points_before, cloud.points_after) == (6000, 6000)
    expected = np.concatenate([transform_points(transforms[k], scans[k].points.astype(np.float64))
                               for k in (1, 0)]).astype(np.float32)  # -20 ms is nearer
    np.testing.assert_array_equal(cloud.points, expected)
    np.testing.assert_array_equal(cloud.scan_index, np.repeat([0, 1], 3000))


def test_height_band_filters_in_the_reference_frame_and_takes_more_scans() -> None:
    scans, transforms = _window([-300, -100, 100, 250, 600, 800, 900])
    cfg = dataclasses.replace(AccumulateConfig(), z_min=-1.0, z_max=1.0)
    cloud = accumulate(scans, transforms, T0, cfg, seed=1)
    assert cloud.points[:, 2].min() >= -1.0 and cloud.points[:, 2].max() <= 1.0
    z = [transform_points(T, s.points.astype(np.float64))[:, 2].astype(np.float32)
         for s, T in zip(scans, transforms, strict=True)]
    in_band = [int(np.count_nonzero((zk >= -1.0) & (zk <= 1.0))) for zk in z]
    assert cloud.points_before == sum(in_band[k] for k in _used(cloud, scans)) >= 16384
    assert cloud.num_scans > 3  # the band removed enough that more than 3 scans were needed


def test_radius_outlier_filter_removes_isolated_returns() -> None:
    scans, transforms = _window([-100, 100, 250])
    stray = np.column_stack([np.arange(20) * 2.0 + 20.0, np.zeros(20), np.zeros(20)]).astype(np.float32)
    noisy = dataclasses.replace(scans[0], points=np.concatenate([scans[0].points, stray]))
    cfg = dataclasses.replace(AccumulateConfig(), outlier_radius=0.3, outlier_min_neighbours=2)
    cloud = accumulate([noisy, *scans[1:]], transforms, T0, cfg, seed=1)
    assert cloud.points_before == 18000  # the 20 strays went, every wall point stayed
    world = transform_points(_T_world_ref(T0), cloud.points.astype(np.float64))
    np.testing.assert_allclose(world[:, 0], WALL_X, atol=2e-5)


def test_radius_inliers_match_ball_counts() -> None:
    from uscenes_tools.accumulate import _radius_inliers

    points = np.random.default_rng(5).uniform(0, 3, size=(3000, 3)).astype(np.float32)
    counts = cKDTree(points).query_ball_point(points, r=0.2, return_length=True)
    for neighbours in (0, 1, 2, 4):
        np.testing.assert_array_equal(_radius_inliers(points, 0.2, neighbours),
                                      counts - 1 >= neighbours)


def test_no_scans_gives_an_empty_cloud() -> None:
    cloud = accumulate([], [], T0, AccumulateConfig(), seed=0)
    assert cloud.points.shape == (0, 3) and cloud.origins.shape == (0, 3)
    assert cloud.points_before == cloud.points_after == 0


def test_frame_seed_is_stable_and_distinct() -> None:
    assert frame_seed(4, "scene_000", 0, T0) == 4285360095129480534  # sha256, any process
    seeds = {frame_seed(4, "scene_000", k, T0) for k in range(100)}
    seeds |= {frame_seed(5, "scene_000", 0, T0), frame_seed(4, "scene_001", 0, T0),
              frame_seed(4, "scene_000", 0, T0 + 1)}
    assert len(seeds) == 103 and all(0 <= s < 2**63 for s in seeds)


def test_bad_input_is_refused() -> None:
    scans, transforms = _window([0, 100])
    with pytest.raises(StageError, match="2 scans but 1 transforms"):
        accumulate(scans, transforms[:1], T0, AccumulateConfig(), seed=0)
    with pytest.raises(StageError, match=r"t=1716815835\.940639990"):
        accumulate(scans, [transforms[0], np.eye(3)], T0, AccumulateConfig(), seed=0)
    with pytest.raises(ConfigError, match="num_points"):
        accumulate(scans, transforms, T0, dataclasses.replace(AccumulateConfig(), num_points=0), 0)
    with pytest.raises(ConfigError, match="z_min"):
        accumulate(scans, transforms, T0, dataclasses.replace(AccumulateConfig(), z_min=2.0, z_max=1.0), 0)


@pytest.mark.parametrize("num_points", [4000, 16384, 40000])
def test_unfiltered_path_moves_only_kept_points_and_matches_the_filtered_path(num_points: int) -> None:
    """Without a filter, only the points kept are moved into the reference frame; the cloud is
    the one the general path (move all, filter, subsample) makes, bit for bit. A band that
    keeps every point but is too narrow for the no-filter bound takes the general path."""
    scans, transforms = _window([-40, 0, 30, 70], count=7000)
    fast = AccumulateConfig(num_points=num_points, max_scans=4)
    general = dataclasses.replace(fast, z_min=-12.0, z_max=12.0)  # |z| < 12 m for every point here
    seed = frame_seed(4, "scene_000", 7, T0)
    a = accumulate(scans, transforms, T0, fast, seed)
    b = accumulate(scans, transforms, T0, general, seed)
    for name in ("points", "origins", "scan_index", "scan_stamps_ns"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), name
    assert (a.points_before, a.points_after) == (b.points_before, b.points_after)
