"""Unit tests of the simulator's models: parameters, meshes, layout, trajectories, sensors."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import wlsonar
from wlsonar.range_image_protocol import RangeImage

from uscenes_tools.errors import ConfigError
from uscenes_tools.sim import dvl, faults, meshes, sonar
from uscenes_tools.sim.camera import PinholeCamera
from uscenes_tools.sim.caster import MeshCaster, rotate
from uscenes_tools.sim.layout import capsule_distance, plan_layout
from uscenes_tools.sim.noise import make_lattice
from uscenes_tools.sim.params import RigParams, SynthParams
from uscenes_tools.sim.trajectory import TRAJECTORY_KINDS, Trajectory, follow_terrain, plan_path
from uscenes_tools.sim.water import PRESETS, conditions_for
from uscenes_tools.sim.world import build_world, draw_seabed

NS = 1_000_000_000


# -- parameters ------------------------------------------------------------------------------
@pytest.mark.parametrize("bad, message", [
    (dict(sessions=(9,)), "unknown session 9"),
    (dict(sessions=(1,)), "unknown session 1"),
    (dict(sessions=()), "at least one session"),
    (dict(seconds=0.0), "seconds"),
    (dict(seconds=-3.0), "seconds"),
    (dict(fmt="rosbag"), "format"),
    (dict(camera_hz=30.0), "10-15 Hz"),
    (dict(width=8), "width"),
])
def test_bad_parameters_name_the_parameter(bad: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        SynthParams(**bad)


def test_parameters_round_trip_and_scene_digest() -> None:
    params = SynthParams(sessions=(2, 4), seconds=12.5, fmt="bag", organized=True,
                         rig=RigParams(sonar_pitch_deg=15.0))
    assert SynthParams.from_dict(params.to_dict()) == params
    digest = params.scene_digest(4, 0)
    assert digest == SynthParams.from_dict(params.to_dict()).scene_digest(4, 0)
    assert digest != params.scene_digest(4, 1)
    assert digest != SynthParams(**{**params.to_dict(), "seed": 1,
                                    "rig": params.rig, "sessions": (2, 4)}).scene_digest(4, 0)
    # The set of sessions does not change a scene's bytes: it is not part of its digest.
    assert digest == SynthParams(sessions=(4,), seconds=12.5, fmt="bag", organized=True,
                                 rig=RigParams(sonar_pitch_deg=15.0)).scene_digest(4, 0)


def test_rig_extrinsics() -> None:
    rig = RigParams()
    T = rig.T_base_sonar()
    # Driver axes: x forward (pitched down), y right, z down.
    assert T[:3, 0] @ [1, 0, 0] > 0.9 and T[2, 0] < 0  # forward and looking down
    np.testing.assert_allclose(T[:3, 1], [0, -1, 0], atol=1e-12)  # y right = -y of base_link
    assert T[2, 2] < -0.9  # z down
    optical = RigParams.T_camera_link_optical()[:3, :3]
    np.testing.assert_allclose(optical, [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-12)


def test_session_4_is_the_odd_one_out() -> None:
    """The held-out dive differs clearly in water colour, light and turbidity."""
    train = [PRESETS[s] for s in (2, 3, 5, 6, 7, 8)]
    held_out = conditions_for(4)
    for c in train:
        assert c.backscatter[2] > 5 * c.backscatter[0]  # blue-green water, red absorbed
        assert held_out.turbidity > c.turbidity and held_out.marine_snow > c.marine_snow
        assert sum(held_out.ambient) < 0.5 * sum(c.ambient)
    assert np.argmin(held_out.backscatter) == 2  # olive: blue is absorbed
    with pytest.raises(ConfigError, match="unknown session 9"):
        conditions_for(9)



def test_sediment_echo_follows_the_sediment() -> None:
    """Finer, darker sediment echoes weaker in every dive, and the held-out mud the weakest, so
    the training dives show the model what a weak seabed echo looks like without showing it
    session 4's water."""
    train = sorted((PRESETS[s] for s in (2, 3, 5, 6, 7, 8)), key=lambda c: c.seabed_reflectivity)
    assert len({c.seabed_reflectivity for c in train}) >= 4  # not one value for every dive
    assert "muddy" in train[0].description and "gravel" in train[-1].description
    assert conditions_for(4).seabed_reflectivity < train[0].seabed_reflectivity
    assert sum(conditions_for(4).sediment_albedo) < sum(train[0].sediment_albedo)

# -- meshes, layout, trajectories ------------------------------------------------------------
@pytest.mark.parametrize("part", [
    meshes.icosphere(2), meshes.hull(10.0, 4.0, 2.0),
    meshes.cylinder(np.zeros(2), 0.0, 3.0, lambda t, z: 0.3 + 0 * t),
    meshes.oriented_box(np.zeros(3), 0.3, np.array([4.0, 1.0, 2.0]), 0.5),
], ids=["icosphere", "hull", "cylinder", "box"])
def test_mesh_normals_point_outwards(part: meshes.MeshPart) -> None:
    centroids = part.vertices[part.triangles].mean(axis=1)
    outward = ((centroids - part.vertices.mean(axis=0)) * meshes.face_normals(
        part.vertices, part.triangles)).sum(axis=1)
    assert (outward > 0).all()


@pytest.fixture(scope="module", params=TRAJECTORY_KINDS)
def scene_world(request: pytest.FixtureRequest) -> tuple:
    rng = np.random.default_rng(11)
    plan = plan_path(request.param, rng, 20.0)
    layout = plan_layout(plan, rng, 20.0)
    world = build_world(layout, draw_seabed(rng, layout, make_lattice(rng)), conditions_for(2), rng)
    caster = MeshCaster(world.vertices, world.triangles)
    trajectory = follow_terrain(plan, lambda xy: caster.highest_surface(xy), rng, 5 * NS)
    return layout, world, caster, trajectory


def test_world_has_structures_with_ids_and_materials(scene_world: tuple) -> None:
    layout, world, _, _ = scene_world
    ids = set(np.unique(world.triangle_structure).tolist())
    meshed = {s.id for s in layout.structures if s.kind != "mound"}
    assert meshed <= ids and 0 in ids
    assert world.materials.shape[0] == 1 + max(s.id for s in layout.structures)
    assert (world.reflectivity > 0).all()
    assert np.isfinite(world.vertices).all() and np.isfinite(world.vertex_normals).all()


def test_tall_structures_keep_clear_of_the_path(scene_world: tuple) -> None:
    layout, _, _, trajectory = scene_world
    xy = trajectory.positions[:, :2]
    for spec in layout.structures:
        if spec.is_low:
            continue
        p0, p1, radius = spec.footprint()
        assert capsule_distance(xy, p0, p1).min() > radius + 0.5, spec


def test_trajectory_speed_smoothness_and_altitude(scene_world: tuple) -> None:
    _, _, caster, trajectory = scene_world
    stamps = 5 * NS + np.arange(0, 20 * NS, NS // 10)
    speed = np.linalg.norm(trajectory.velocities_at(stamps)[:, :2], axis=1)
    assert speed.min() >= 0.09 and speed.max() <= 0.52
    poses = trajectory.poses_at(stamps)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 0.06  # 10 Hz, < 0.6 m/s in 3-D: no jumps
    ground = caster.highest_surface(poses[:, :2, 3])
    assert (poses[:, 2, 3] - ground).min() > 1.0  # never scraping the seabed or a rock


@pytest.mark.parametrize("kind", TRAJECTORY_KINDS)
@pytest.mark.parametrize("seconds", [0.5, 2.0, 45.0])
def test_plans_of_any_length(kind: str, seconds: float) -> None:
    plan = plan_path(kind, np.random.default_rng(1), seconds)
    assert np.isfinite(plan.xy).all() and np.isfinite(plan.yaw).all()
    np.testing.assert_allclose(plan.xy[np.searchsorted(plan.times_s, 0.0)], 0.0, atol=1e-9)
    assert plan.times_s[0] < 0 and plan.times_s[-1] > seconds


def test_trajectory_poses_are_rigid() -> None:
    t = np.linspace(-2, 12, 300)
    trajectory = Trajectory(0, t, np.column_stack([0.3 * t, np.sin(t), 0 * t + 2]),
                            np.column_stack([0.05 * np.sin(t), 0 * t, 0.2 * t]))
    T = trajectory.poses_at(np.array([0, 3 * NS, 7 * NS]))
    for R in T[:, :3, :3]:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(T[1, :3, 3], [0.9, math.sin(3.0), 2.0], atol=1e-3)


# -- sonar -----------------------------------------------------------------------------------
def test_beam_layout_matches_wlsonar_range_image_to_xyz() -> None:
    """Our beam (row, column) -> direction is the one of the Water Linked protocol decoder."""
    pixels = np.zeros(sonar.BEAMS_V * sonar.BEAMS_H, dtype=np.uint32)
    probe = [0, 255, 64 * 256 - 1, 31 * 256 + 100, 63 * 256]
    pixels[probe] = 13107  # 10 m at 25/32768 m per unit
    image = RangeImage(width=sonar.BEAMS_H, height=sonar.BEAMS_V, fov_horizontal=90.0,
                       fov_vertical=40.0, image_pixel_scale=sonar.PIXEL_SCALE,
                       image_pixel_data=pixels.tolist())
    xyz = wlsonar.range_image_to_xyz(image)
    directions = sonar.beam_directions().reshape(-1, 3)
    for index in probe:
        expected = directions[index] * 13107 * sonar.PIXEL_SCALE
        np.testing.assert_allclose(np.array(xyz[index]), expected,
                                   atol=1e-9)


def _plane(height: float, size: float = 60.0) -> MeshCaster:
    v = np.array([[-size, -size, height], [size, -size, height], [size, size, height],
                  [-size, size, height]], dtype=np.float32)
    return MeshCaster(v, np.array([[0, 1, 2], [0, 2, 3]]))


def _level_sonar(altitude: float, pitch_deg: float) -> np.ndarray:
    """T_world_sonar of a sonar ``altitude`` above z = 0, pitched down, driver axes."""
    T = RigParams(sonar_xyz=(0.0, 0.0, 0.0), sonar_pitch_deg=pitch_deg).T_base_sonar()
    T[2, 3] = altitude
    return T


def test_first_returns_on_a_flat_seabed_are_analytic() -> None:
    altitude = 2.0
    T = _level_sonar(altitude, 20.0)
    t, triangle, cos_inc = sonar.first_returns(_plane(0.0), T, 15.0)
    dirs_world = rotate(sonar.beam_directions().reshape(-1, 3), T[:3, :3]).reshape(64, 256, 3)
    down = -dirs_world[..., 2]
    expected = np.where(down > 0, altitude / np.maximum(down, 1e-9), np.inf)
    expected[expected > 15.0] = np.inf
    hit = np.isfinite(expected)
    np.testing.assert_array_equal(np.isfinite(t), hit)
    np.testing.assert_allclose(t[hit], expected[hit], rtol=1e-5)
    np.testing.assert_allclose(cos_inc[hit], down[hit], atol=1e-5)
    assert (triangle[hit] >= 0).all() and (triangle[~hit] == -1).all()


def test_ping_quantises_adds_noise_and_drops_grazing_returns() -> None:
    T = _level_sonar(2.0, 20.0)
    model = sonar.SonarModel(outlier_fraction=0.0)
    rng = np.random.default_rng(3)
    ping = sonar.simulate_ping(_plane(0.0), T, np.array([0.55], np.float32),
                               np.zeros(2, np.int32), model, rng)
    exact, _, cos_inc = sonar.first_returns(_plane(0.0), T, 15.0)
    valid = ping.valid
    units = ping.ranges[valid] / sonar.PIXEL_SCALE
    np.testing.assert_allclose(units, np.round(units), atol=1e-3)  # on the protocol's grid
    # The beam's own surface won: only the range noise is off the exact range.
    own = ping.echo == sonar.SURFACE
    error = ping.ranges[own] - exact[own]
    sigma = model.range_noise * exact[own] ** model.range_noise_exponent
    assert np.abs(error).max() < 5 * sigma.max() + sonar.PIXEL_SCALE
    assert 0.3 < np.std(error / sigma) < 1.5
    # Strong echoes mostly return, grazing ones mostly not. The real device loses ~19 % of
    # its returning beams from one scan to the next (P(return | returned) = 0.81), so a
    # steep echo returns 80-95 % of the time, not > 90 % (the old first-return model).
    steep, grazing = cos_inc > 0.45, (cos_inc > 0) & (cos_inc < 0.2) & np.isfinite(exact)
    assert valid[steep].mean() > 0.8 and valid[grazing].mean() < valid[steep].mean() - 0.3


def test_strongest_echo_is_the_surface_or_a_competing_echo() -> None:
    """Most beams report their own surface; the rest a neighbour's surface in the footprint,
    a ghost behind or in front (0.35-3 m off), or an outlier in the water."""
    T = _level_sonar(2.0, 20.0)
    ping = sonar.simulate_ping(_plane(0.0), T, np.array([0.55], np.float32),
                               np.zeros(2, np.int32), sonar.SonarModel(), np.random.default_rng(4))
    exact, _, _ = sonar.first_returns(_plane(0.0), T, 15.0)
    kinds = np.bincount(ping.echo[ping.valid], minlength=len(sonar.ECHO_KINDS))
    share = kinds / kinds.sum()
    assert share[sonar.SURFACE] > 0.4 and share[sonar.SURFACE] + share[sonar.FOOTPRINT] > 0.8
    assert 0.02 < share[sonar.BEHIND] < 0.15 and 0.02 < share[sonar.IN_FRONT] < 0.15
    behind, in_front = ping.echo == sonar.BEHIND, ping.echo == sonar.IN_FRONT
    assert (ping.ranges[behind] > exact[behind] + 0.2).all()
    assert (ping.ranges[in_front] < exact[in_front] - 0.2).all()


def test_outliers_lie_in_front_of_the_surface() -> None:
    T = _level_sonar(2.0, 20.0)
    model = sonar.SonarModel(outlier_fraction=0.2)
    ping = sonar.simulate_ping(_plane(0.0), T, np.array([1.0], np.float32),
                               np.zeros(2, np.int32), model, np.random.default_rng(5))
    exact, _, _ = sonar.first_returns(_plane(0.0), T, 15.0)
    assert 0.1 < ping.outlier[ping.valid].mean() < 0.3
    assert (ping.ranges[ping.outlier] < exact[ping.outlier] - 0.02).all()


def test_organized_and_unorganized_points_agree() -> None:
    ping = sonar.simulate_ping(_plane(0.0), _level_sonar(2.0, 20.0), np.array([0.6], np.float32),
                               np.zeros(2, np.int32), sonar.SonarModel(), np.random.default_rng(1))
    points, beams = sonar.ping_points(ping)
    grid = sonar.organized_points(ping)
    finite = np.isfinite(grid).all(axis=-1)
    assert finite.sum() == points.shape[0] == beams.size
    np.testing.assert_array_equal(grid[finite], points)
    assert np.isnan(grid[~finite]).all()
    intensity = sonar.intensity_of(ping.strength_db.reshape(-1)[beams])
    assert intensity.dtype == np.float32 and (intensity >= 0).all() and (intensity <= 255).all()


# -- camera ----------------------------------------------------------------------------------
def test_pixel_rays_reproject_onto_their_pixels() -> None:
    camera = PinholeCamera.from_rig(RigParams(), 160, 96)
    rays = camera.pixel_rays().astype(np.float64)
    projected, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), camera.K, camera.D)
    u, v = np.meshgrid(np.arange(160), np.arange(96))
    np.testing.assert_allclose(projected.reshape(-1, 2), np.column_stack([u.ravel(), v.ravel()]),
                               atol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-6)
    info = camera.camera_info(123, "camera_optical_frame")
    assert info.distortion_model == "plumb_bob" and info.D.shape == (5,)
    assert math.isclose(math.degrees(info.horizontal_fov_rad), 80.0, abs_tol=0.5)


# -- clocks, faults, DVL ---------------------------------------------------------------------
def test_schedules_rates_latencies_and_faults() -> None:
    rng = np.random.default_rng(2)
    timing = faults.scene_timing(rng, 10 * NS, 120.0, 12.0, 20.0, True, 3 * NS)
    image, sonar_stream = timing.streams["image"], timing.streams["sonar"]
    assert abs(np.median(np.diff(image.true_ns)) / 1e9 - 1 / 12) < 1e-3
    rate = 1e9 / np.median(np.diff(sonar_stream.true_ns))
    # The real 3D-15 scans every 166.6 +- 0.35 ms (6.0 Hz): was 5.0-6.0 Hz with > 2 ms jitter.
    period = np.diff(sonar_stream.true_ns)
    assert 5.9 <= rate <= 6.1 and 2e5 < period.std() < 5e5  # jitter
    for s in timing.streams.values():
        assert (s.true_ns >= timing.start_ns).all() and (s.true_ns < timing.end_ns).all()
        assert (s.latency_ns >= 3_000_000).all() and (s.latency_ns <= 150_000_000).all()
        assert 0.0 < s.dropped.size / s.true_ns.size < 0.06
        assert s.duplicated.size <= faults.MAX_DUPLICATES
        assert not np.isin(s.duplicated, s.dropped).any()
        assert (s.duplicate_log_ns > s.log_ns[s.duplicated]).all()
    assert np.median(image.latency_ns) > np.median(sonar_stream.latency_ns)
    np.testing.assert_array_equal(sonar_stream.header_ns - sonar_stream.true_ns, 3 * NS)
    np.testing.assert_array_equal(image.header_ns, image.true_ns)


def test_no_faults_means_no_drops_or_duplicates() -> None:
    timing = faults.scene_timing(np.random.default_rng(2), 0, 30.0, 12.0, 20.0, False, 0)
    for s in timing.streams.values():
        assert s.dropped.size == 0 and s.duplicated.size == 0


def test_dead_reckoning_starts_true_and_drifts_slowly() -> None:
    t = np.linspace(-2, 62, 1300)
    trajectory = Trajectory(0, t, np.column_stack([0.3 * t, 0.1 * np.sin(0.2 * t), 2 + 0 * t]),
                            np.column_stack([0 * t, 0 * t, 0.05 * t]))
    stamps = np.arange(0, 60 * NS, NS // 20)
    rng = np.random.default_rng(0)
    errors = dvl.draw_errors(rng)
    published = dvl.dead_reckoning(trajectory, stamps, errors, rng)
    true = trajectory.poses_at(stamps)
    error = np.linalg.norm(published[:, :2, 3] - true[:, :2, 3], axis=1)  # horizontal drift
    steps = np.linalg.norm(np.diff(true[:, :3, 3], axis=0), axis=1)
    travelled = np.concatenate([[0], np.cumsum(steps)])
    assert error[0] < 1e-9
    assert np.abs(published[:, 2, 3] - true[:, 2, 3]).max() < 5 * errors.depth_noise
    assert (error <= 0.02 + 0.03 * travelled).all()
    assert error[-1] > 0.005  # it does drift
    perfect = dvl.DvlErrors(0.0, 0.0, 0.0, (0.0, 0.0), 0.0, 0.0, 0.0)
    exact = dvl.dead_reckoning(trajectory, stamps, perfect, rng)
    assert np.abs(exact[:, :3, 3] - true[:, :3, 3]).max() < 2e-3  # trapezoidal integration only
