"""Underwater image formation: distance, water, visibility of structures, texture, noise."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from uscenes_tools.geometry import make_transform, rpy_to_quat
from uscenes_tools.sim.camera import PinholeCamera
from uscenes_tools.sim.caster import MeshCaster
from uscenes_tools.sim.layout import SceneLayout, StructureSpec
from uscenes_tools.sim.noise import make_lattice
from uscenes_tools.sim.params import RigParams
from uscenes_tools.sim.render import Renderer
from uscenes_tools.sim.trajectory import plan_path
from uscenes_tools.sim.water import conditions_for
from uscenes_tools.sim.world import MATERIAL_COLUMNS, Seabed, WorldMesh, build_world, material_table

RIG = RigParams()
CAMERA = PinholeCamera.from_rig(RIG, 160, 96)


def wall_world(distance: float, session: int = 2) -> WorldMesh:
    """A quay wall (block texture) facing the camera at ``distance`` m, nothing else."""
    v = np.array([[distance, -40, -20], [distance, 40, -20], [distance, 40, 20],
                  [distance, -40, 20]], dtype=np.float32)
    spec = StructureSpec(1, "quay_wall", (distance, 0.0), np.pi / 2, (80.0, 1.0, 40.0))
    materials = material_table((spec,), conditions_for(session), np.random.default_rng(0))
    return WorldMesh(v, np.array([[0, 2, 1], [0, 3, 2]], np.int32), np.array([1, 1], np.int32),
                     np.tile(np.array([[-1.0, 0, 0]], np.float32), (4, 1)), materials, (spec,),
                     make_lattice(np.random.default_rng(1)))


def render(world: WorldMesh, session: int = 2, pose: np.ndarray | None = None,
           frame: int = 0, **step: int) -> np.ndarray:
    renderer = Renderer(world, MeshCaster(world.vertices, world.triangles), CAMERA,
                        conditions_for(session), RIG.T_base_optical(), np.random.default_rng(2), 90, **step)
    level = make_transform(np.zeros(3), rpy_to_quat(0.0, -np.deg2rad(RIG.camera_pitch_deg), 0.0))
    return renderer.render(level if pose is None else pose, 1.0, frame)


def test_farther_is_dimmer_and_closer_to_the_water_colour() -> None:
    water = render(wall_world(1000.0)).reshape(-1, 3).mean(axis=0)
    contrast = []
    for distance in (2.0, 4.0, 7.0, 10.0):
        wall = render(wall_world(distance)).reshape(-1, 3).mean(axis=0)
        contrast.append(np.abs(wall - water).sum())
    assert contrast == sorted(contrast, reverse=True)
    assert contrast[0] > 4 * contrast[-1]


def test_red_is_absorbed_first() -> None:
    near = render(wall_world(2.0)).reshape(-1, 3).mean(axis=0)  # BGR
    far = render(wall_world(6.0)).reshape(-1, 3).mean(axis=0)
    assert far[2] / far[1] < near[2] / near[1]


def test_held_out_session_looks_different() -> None:
    clear = [render(wall_world(4.0, s), session=s).reshape(-1, 3).mean(axis=0) for s in (2, 6, 8)]
    held_out = render(wall_world(4.0, 4), session=4).reshape(-1, 3).mean(axis=0)
    for c in clear:
        assert c[0] > c[2]  # blue over red: blue-green water
        assert np.abs(held_out - c).sum() > 40
    assert held_out[0] < held_out[1] and held_out[0] < held_out[2]  # olive: little blue


def test_texture_and_noise() -> None:
    world = wall_world(3.0)
    a, b = render(world, frame=0), render(world, frame=0)
    np.testing.assert_array_equal(a, b)  # deterministic
    c = render(world, frame=1)
    assert np.abs(a.astype(int) - c).mean() > 0.3  # sensor noise changes from frame to frame
    grey = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY).astype(float)
    detail = grey - cv2.GaussianBlur(grey, (0, 0), 3)
    assert detail.std() > 2.0  # block joints, stains and grain: something to see


def rocky_world() -> tuple[WorldMesh, np.ndarray]:
    """A flat seabed with a row of rocks in front of the camera, and the camera's pose."""
    rng = np.random.default_rng(4)
    plan = plan_path("transect", rng, 5.0)
    rocks = tuple(StructureSpec(k + 1, "rock", (4.0 + 0.6 * k, -1.5 + 1.5 * k), 0.3 * k,
                                (0.5, 0.45, 0.4), {"sink": 0.3, "lumpiness": 0.3, "tilt": 0.1})
                  for k in range(3))
    layout = SceneLayout(plan, rocks, "rock_pile")
    seabed = Seabed((0.0, 0.0), (), 0.05, (), make_lattice(rng))
    world = build_world(layout, seabed, conditions_for(2), rng)
    return world, make_transform(np.array([0.0, 0.0, 2.0]), rpy_to_quat(0.0, 0.0, 0.0))


@pytest.fixture(scope="module")
def rocky_scene() -> tuple[np.ndarray, np.ndarray]:
    """The rocky world's image and structure mask."""
    world, pose = rocky_world()
    image = render(world, pose=pose)
    T_world_optical = pose @ RIG.T_base_optical()
    hits = MeshCaster(world.vertices, world.triangles).cast(
        T_world_optical[:3, 3], CAMERA.pixel_rays() @ T_world_optical[:3, :3].T)
    ids = world.triangle_structure[np.maximum(hits.triangle, 0)]
    structure = np.where(hits.triangle >= 0, ids, -1)
    return image, structure.reshape(CAMERA.height, CAMERA.width)


def test_structures_are_visible(rocky_scene: tuple[np.ndarray, np.ndarray]) -> None:
    """Image edges line up with the outlines of the structures (what a network must see)."""
    image, structure = rocky_scene
    is_rock = structure > 0
    assert 0.02 < is_rock.mean() < 0.6
    grey = cv2.GaussianBlur(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(float), (0, 0), 1.0)
    gradient = np.hypot(cv2.Sobel(grey, cv2.CV_64F, 1, 0), cv2.Sobel(grey, cv2.CV_64F, 0, 1))
    outline = cv2.dilate(is_rock.astype(np.uint8), np.ones((3, 3))) != cv2.erode(
        is_rock.astype(np.uint8), np.ones((3, 3)))
    assert gradient[outline].mean() > 1.5 * gradient[~outline].mean()


def test_material_table_columns() -> None:
    world = wall_world(3.0)
    assert world.materials.shape == (2, MATERIAL_COLUMNS)
    assert world.reflectivity[1] == pytest.approx(0.95)


def test_reused_buffers_do_not_leak_between_frames() -> None:
    """One renderer and caster over several frames (buffers reused) = a fresh one per frame."""
    world = wall_world(3.0)
    renderer = Renderer(world, MeshCaster(world.vertices, world.triangles), CAMERA,
                        conditions_for(2), RIG.T_base_optical(), np.random.default_rng(2), 90)
    level = make_transform(np.zeros(3), rpy_to_quat(0.0, -np.deg2rad(RIG.camera_pitch_deg), 0.0))
    turned = make_transform(np.array([0.5, 0.2, 0.0]), rpy_to_quat(0.0, 0.0, 0.3))
    first = renderer.render(level, 1.0, 0)
    second = renderer.render(turned, 1.0, 1)
    np.testing.assert_array_equal(second, render(world, pose=turned, frame=1))
    np.testing.assert_array_equal(first, render(world, frame=0))  # not overwritten by frame 1
    np.testing.assert_array_equal(renderer.render(level, 1.0, 0), first)


def test_caster_hits_survive_later_casts() -> None:
    """Hits of one cast stay valid after casts of other rays and other ray counts."""
    world = wall_world(3.0)
    caster = MeshCaster(world.vertices, world.triangles)
    rays = CAMERA.pixel_rays()
    ahead = caster.cast(np.zeros(3), rays[:, [2, 0, 1]])  # optical z -> world x: the wall
    expected = (ahead.t.copy(), ahead.primitive_ids.copy(), ahead.uv.copy())
    back = caster.cast(np.zeros(3), -rays[:, [2, 0, 1]])  # away from the wall: all misses
    few = caster.cast(np.zeros(3), rays[:10, [2, 0, 1]])
    assert np.isfinite(ahead.t).all() and not np.isfinite(back.t).any()
    np.testing.assert_array_equal(few.t, expected[0][:10])
    for got, want in zip((ahead.t, ahead.primitive_ids, ahead.uv), expected, strict=True):
        np.testing.assert_array_equal(got, want)


def test_interpolated_render_stays_close_to_casting_every_pixel() -> None:
    """The shipped camera casts every second pixel per axis, plus every cell whose samples
    disagree (silhouettes, depth jumps, creases), and interpolates the rest. On rocks in front
    of a seabed it stays within a grey level of casting every pixel on average, less than the
    JPEG q90 error every stored frame carries (benchmarks/camera_interpolation.py measures the
    demo's frames, also at the model's input)."""
    world, pose = rocky_world()
    shipped = render(world, pose=pose).astype(float)
    every_pixel = render(world, pose=pose, step=1).astype(float)
    _, jpeg = cv2.imencode(".jpg", shipped.astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 90])
    jpeg_error = np.abs(cv2.imdecode(jpeg, cv2.IMREAD_COLOR) - shipped).mean()
    interpolation_error = np.abs(shipped - every_pixel).mean()
    assert 0 < interpolation_error < min(1.0, jpeg_error), (interpolation_error, jpeg_error)
