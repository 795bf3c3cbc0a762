"""The camera geometry the projection-based models use: projection, masking, flip, undistortion,
and the loader's per-frame geometry."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from aquabev.camera import flip_geometry, pinhole_camera, rescale_intrinsics
from aquabev.data import Lens, ShardDataset, Undistorter, bev_flip
from aquabev.geometry import CameraGeometry, normalised_to_pixels, project_points, unproject_pixels
from aquabev.model.lifting import DeformableSampler, record_sampling

SIZE = (64, 112)  # (H, W)


def _cv2_pixels(points_ref: np.ndarray, K: np.ndarray, T_ref_camera: np.ndarray, D=None) -> np.ndarray:
    T = np.linalg.inv(T_ref_camera)
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    pixels, _ = cv2.projectPoints(points_ref.reshape(-1, 1, 3), rvec, T[:3, 3], K,
                                  np.zeros(5) if D is None else D)
    return pixels.reshape(-1, 2)


def test_a_known_point_projects_to_the_pixel_of_cv2_project_points() -> None:
    K, T = pinhole_camera(SIZE, hfov_deg=75.0, pitch_deg=20.0, position=(-0.3, 0.2, 0.5))
    K[0, 2] += 3.5  # an off-centre principal point
    points = np.array([[4.0, 1.0, -1.0], [2.5, -0.7, -0.9], [7.0, 0.0, 0.3]])
    uv, in_view, depth = project_points(torch.tensor(points), CameraGeometry.stack(K[None], T[None]), SIZE)
    pixels = normalised_to_pixels(uv, SIZE)[0].numpy()
    np.testing.assert_allclose(pixels, _cv2_pixels(points, K, T), atol=1e-3)
    assert in_view.all() and (depth > 0).all()


def test_points_behind_the_camera_are_masked_before_the_division() -> None:
    K, T = pinhole_camera(SIZE, pitch_deg=0.0, position=(0.0, 0.0, 0.0))
    # Directly behind (would project to the image centre after a sign flip), on the camera
    # plane (division by zero) and in front.
    points = torch.tensor([[-3.0, 0.0, 0.0], [0.0, 0.5, 0.0], [3.0, 0.0, 0.0]])
    uv, in_view, depth = project_points(points, CameraGeometry.stack(K[None], T[None]), SIZE)
    assert in_view.tolist() == [[False, False, True]]
    assert torch.isfinite(uv).all()
    assert (uv[0, :2].abs() > 1).all()  # pushed outside the image: grid_sample reads zeros there
    assert depth[0, 0] < 0


def test_unprojection_inverts_projection() -> None:
    K, T = pinhole_camera(SIZE)
    geometry = CameraGeometry.stack(K[None], T[None])
    pixels = torch.tensor([[10.0, 20.0], [56.0, 40.5], [100.0, 60.0]])
    points = unproject_pixels(pixels, torch.tensor([1.5, 6.0]), geometry)  # (1, 2, 3, 3)
    uv, in_view, depth = project_points(points.reshape(1, -1, 3), geometry, SIZE)
    assert in_view.all()
    torch.testing.assert_close(normalised_to_pixels(uv, SIZE)[0], pixels.repeat(2, 1), atol=1e-3, rtol=0)
    torch.testing.assert_close(depth[0], torch.tensor([1.5, 1.5, 1.5, 6.0, 6.0, 6.0]), atol=1e-4, rtol=0)


def _render_points(points: np.ndarray, K: np.ndarray, T: np.ndarray) -> np.ndarray:
    """A synthetic frame: one bright pixel per 3-D point (pixel k covers [k - 0.5, k + 0.5))."""
    image = np.zeros((*SIZE, 3), np.uint8)
    for u, v in _cv2_pixels(points, K, T):
        image[int(np.floor(v + 0.5)), int(np.floor(u + 0.5))] = 255
    return image


def test_flipped_geometry_is_the_geometry_of_the_flipped_image() -> None:
    K, T = pinhole_camera(SIZE, pitch_deg=15.0, position=(-0.2, 0.35, 0.4))  # off-axis: not symmetric
    points = np.array([[3.0, 1.2, -1.0], [5.0, -2.0, -0.5], [2.0, 0.3, -1.2], [6.0, 2.5, 0.5]])
    flipped_image, = bev_flip(_render_points(points, K, T))
    K2, T2 = flip_geometry(K, T, SIZE[1])
    # The flipped world (y -> -y) seen through the flipped geometry is the flipped image.
    mirrored = points * np.array([1.0, -1.0, 1.0])
    np.testing.assert_array_equal(_render_points(mirrored, K2, T2), flipped_image)
    np.testing.assert_allclose(np.linalg.det(T2[:3, :3]), 1.0, atol=1e-9)  # still a rotation
    # And through the model's projection helper: u' = W - 1 - u for every point.
    uv, _, _ = project_points(torch.tensor(points), CameraGeometry.stack(K[None], T[None]), SIZE)
    uv2, _, _ = project_points(torch.tensor(mirrored), CameraGeometry.stack(K2[None], T2[None]), SIZE)
    p, p2 = normalised_to_pixels(uv, SIZE)[0], normalised_to_pixels(uv2, SIZE)[0]
    torch.testing.assert_close(p2[:, 0], SIZE[1] - 1 - p[:, 0], atol=1e-3, rtol=0)
    torch.testing.assert_close(p2[:, 1], p[:, 1], atol=1e-3, rtol=0)


def test_the_loader_undistorts_to_the_pinhole_of_the_same_K() -> None:
    K, T = pinhole_camera((180, 320))
    D = np.array([-0.25, 0.08, 0.001, -0.002, 0.0])
    point = np.array([[3.0, 1.6, -0.9]])
    u_d, v_d = _cv2_pixels(point, K, T, D)[0]
    u, v = _cv2_pixels(point, K, T)[0]
    assert np.hypot(u - u_d, v - v_d) > 5  # the distortion moves it visibly
    image = np.zeros((180, 320, 3), np.uint8)
    cv2.circle(image, (round(u_d), round(v_d)), 2, (255, 255, 255), -1)
    out = Undistorter()(image, Lens(K, D, "plumb_bob"), (320, 180))
    rows, cols = np.nonzero(out[..., 0] > 60)
    weights = out[rows, cols, 0].astype(float)
    centre = np.array([(cols * weights).sum(), (rows * weights).sum()]) / weights.sum()
    np.testing.assert_allclose(centre, [u, v], atol=0.6)


def test_the_loader_yields_geometry_at_the_input_size_and_flips_it(shard_root) -> None:
    size = (32, 56)
    plain = ShardDataset(shard_root, [5], size)[0]
    flipped = ShardDataset(shard_root, [5], size, flip_prob=1.0)[0]
    from uscenes_tools.store import TargetsReader

    camera = TargetsReader(shard_root / "session_05").camera(0)
    K = rescale_intrinsics(camera.K, (camera.width, camera.height), (size[1], size[0]))
    np.testing.assert_allclose(plain["camera_K"].numpy(), K, rtol=1e-6)
    np.testing.assert_allclose(plain["T_ref_camera"].numpy(), camera.T_ref_camera, atol=1e-6)
    K2, T2 = flip_geometry(K, camera.T_ref_camera, size[1])
    np.testing.assert_allclose(flipped["camera_K"].numpy(), K2, rtol=1e-6)
    np.testing.assert_allclose(flipped["T_ref_camera"].numpy(), T2, atol=1e-6)
    torch.testing.assert_close(flipped["image"], plain["image"].flip(-1))


def test_deformable_sampler_reads_at_its_reference_points_with_zero_offsets() -> None:
    torch.manual_seed(0)
    sampler = DeformableSampler(8, heads=2, levels=2, anchors=3, points=2)
    sampler.zero_offsets()
    values = [torch.randn(1, 8, 6, 10), torch.randn(1, 8, 3, 5)]
    reference = torch.rand(1, 4, 3, 2) * 2 - 1
    with record_sampling() as calls:
        out = sampler(torch.randn(1, 4, 8), reference, torch.ones(1, 4, 3, dtype=torch.bool), values)
    assert out.shape == (1, 4, 8)
    for _, loc in calls:  # (B * heads, N, Z * P, 2)
        expected = reference[:, :, :, None].expand(1, 4, 3, 2, 2).reshape(1, 4, 6, 2)
        torch.testing.assert_close(loc, expected.expand(2, -1, -1, -1))
    # An invalid anchor contributes nothing: all invalid -> only the output bias remains.
    none = sampler(torch.randn(1, 4, 8), reference, torch.zeros(1, 4, 3, dtype=torch.bool), values)
    torch.testing.assert_close(none, sampler.out.bias.expand(1, 4, 8))


def test_mixup_partners_of_projection_models_share_the_geometry() -> None:
    from aquabev.data import geometry_partners

    K, T = pinhole_camera(SIZE, position=(-0.1, 0.3, 0.3))  # off the axis: its flip is another camera
    K2, T2 = flip_geometry(K, T, SIZE[1])
    which = np.array([0, 1, 1, 0, 0, 1, 0, 1])
    geometry = CameraGeometry.stack(np.where(which[:, None, None], K2, K), np.where(which[:, None, None], T2, T))
    for seed in range(5):
        partner = geometry_partners(geometry, np.random.default_rng(seed)).numpy()
        assert (which[partner] == which).all()
        assert sorted(partner) == list(range(8))  # a permutation: every frame is used once
    alone = CameraGeometry.stack(np.stack([K, K2]), np.stack([T, T2]))
    assert geometry_partners(alone, np.random.default_rng(0)).tolist() == [0, 1]  # mixed with itself


def _simulator_camera(width: int = 640, height: int = 360):
    """The demo rig's camera as the simulator renders it, without distortion, and its pose."""
    from uscenes_tools.sim.camera import PinholeCamera
    from uscenes_tools.sim.params import RigParams

    camera = PinholeCamera.from_rig(RigParams(), width, height)
    _, T = pinhole_camera((height, width), pitch_deg=10.0, position=(-0.1, 0.05, 0.3))
    return PinholeCamera(width, height, camera.K, np.zeros(5)), T


def _point_seen_by_pixel(camera, T_ref_camera: np.ndarray, u: int, v: int, depth: float) -> np.ndarray:
    """The reference-frame point on the ray the simulator renders pixel (u, v) with."""
    ray = camera.pixel_rays()[v * camera.width + u].astype(np.float64)
    optical = ray / ray[2] * depth
    return (T_ref_camera[:3, :3] @ optical + T_ref_camera[:3, 3])[None]


def test_a_point_projects_onto_the_pixel_the_simulator_renders_it_at() -> None:
    camera, T = _simulator_camera()
    u0, v0 = 417, 93
    point = _point_seen_by_pixel(camera, T, u0, v0, depth=4.0)
    size = (camera.height, camera.width)
    uv, in_view, _ = project_points(torch.tensor(point), CameraGeometry.stack(camera.K[None], T[None]), size)
    np.testing.assert_allclose(normalised_to_pixels(uv, size)[0, 0].numpy(), [u0, v0], atol=1e-3)
    assert in_view.all()


def test_after_the_loaders_resize_the_point_still_lands_on_its_blob() -> None:
    """A blob rendered around pixel (u0, v0), JPEG-coded and resized by the loader, is centred
    where the rescaled K projects the point that pixel sees (integer pixel centres: off by
    (s - 1) / 2 = 0.41 px at this scale under the [0, W] convention)."""
    from aquabev.data import decode_resized

    camera, T = _simulator_camera()
    u0, v0 = 417, 93
    point = _point_seen_by_pixel(camera, T, u0, v0, depth=4.0)
    u, v = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    blob = 255 * np.exp(-((u - u0) ** 2 + (v - v0) ** 2) / (2 * 6.0 ** 2))
    ok, jpeg = cv2.imencode(".jpg", np.repeat(blob[..., None], 3, axis=2).astype(np.uint8),
                            [cv2.IMWRITE_JPEG_QUALITY, 98])
    assert ok
    for size in [(64, 112), (180, 320)]:  # (H, W): a DCT-reduced decode plus area resize, and one exactly at 1/2
        image = decode_resized(jpeg.tobytes(), "jpeg", camera.width, camera.height, size)[..., 0].astype(float)
        rows, cols = np.nonzero(image > 8)
        weights = image[rows, cols]
        centre = np.array([(cols * weights).sum(), (rows * weights).sum()]) / weights.sum()
        K = rescale_intrinsics(camera.K, (camera.width, camera.height), (size[1], size[0]))
        uv, _, _ = project_points(torch.tensor(point), CameraGeometry.stack(K[None], T[None]), size)
        np.testing.assert_allclose(normalised_to_pixels(uv, size)[0, 0].numpy(), centre, atol=0.08)


def test_the_closed_form_pinhole_inverse_is_the_inverse() -> None:
    from aquabev.geometry import pinhole_inverse

    K, _ = pinhole_camera(SIZE)
    K[0, 1] = 0.7  # a skew too
    batch = torch.tensor(np.stack([K, K * np.array([[1.5], [0.8], [1.0]])]))
    torch.testing.assert_close(pinhole_inverse(batch), torch.linalg.inv(batch), rtol=1e-12, atol=1e-12)
