"""Masks: cell centres, polar-sector edges, camera field of view (level, yawed, offset, pitched,
rolled, looking down)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from uscenes_tools.config import GridConfig, PolarConfig
from uscenes_tools.errors import StageError
from uscenes_tools.masks import camera_visible_mask, cell_centres, sector_mask
from uscenes_tools.records import CameraInfo

GRID = GridConfig()
WIDE = PolarConfig(range_min=0.0, range_max=100.0, azimuth_max_deg=90.0)  # does not cut the FOV
# Optical frame (z forward, x right, y down) in a level REP-103 body frame (x fwd, y left, z up).
R_REF_OPTICAL_LEVEL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _camera(hfov_deg: float = 60.0, width: int = 640, height: int = 480) -> CameraInfo:
    """A centred pinhole: with integer pixel centres the image spans [-0.5, width - 0.5], so its
    centre, and the principal point of a symmetric camera, is (width - 1) / 2."""
    fx = (width / 2) / np.tan(np.radians(hfov_deg / 2))
    K = np.array([[fx, 0.0, (width - 1) / 2], [0.0, fx, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return CameraInfo(stamp_ns=0, frame_id="camera_optical_frame", width=width, height=height,
                      K=K, D=np.zeros(5))


def _T_ref_camera(yaw=0.0, pitch=0.0, roll=0.0, position=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Camera body attitude (roll about x, pitch about y: + is nose down, yaw about z: + left)."""
    T = np.eye(4)
    body = Rotation.from_euler("xyz", [roll, pitch, yaw], degrees=True).as_matrix()
    T[:3, :3] = body @ R_REF_OPTICAL_LEVEL
    T[:3, 3] = position
    return T


def _azimuth_deg(origin=(0.0, 0.0)) -> np.ndarray:
    x, y = cell_centres(GRID)
    return np.degrees(np.arctan2(y - origin[1], x - origin[0]))


def test_cell_centres() -> None:
    x, y = cell_centres(GRID)
    assert x.shape == y.shape == (100, 150)
    assert (x[0, 0], y[0, 0]) == pytest.approx((0.05, -7.45))
    assert (x[99, 149], y[99, 149]) == pytest.approx((9.95, 7.45))
    assert (x[50, 75], y[50, 75]) == pytest.approx((5.05, 0.05))  # i along x, j along y


def test_sector_edges() -> None:
    mask = sector_mask(GRID, PolarConfig())
    assert not mask[3, 75] and mask[4, 75]  # r = 0.354 m / 0.453 m against range_min 0.4 m
    assert mask[50, 130] and not mask[50, 131]  # theta = 47.70 / 48.21 deg at x = 5.05 m
    assert mask[50, 19] and not mask[50, 18]  # the same on the right (theta < 0)
    assert mask[99, 84] and not mask[99, 85]  # r = 9.995 / 10.005 m against range_max 10 m
    x, y = cell_centres(GRID)
    r, theta = np.hypot(x, y), np.degrees(np.arctan2(y, x))
    np.testing.assert_array_equal(mask, (r >= 0.4) & (r <= 10.0) & (np.abs(theta) <= 48.0))


def test_level_camera_sees_its_horizontal_fov() -> None:
    mask = camera_visible_mask(GRID, WIDE, _camera(60.0), _T_ref_camera())
    theta = _azimuth_deg()
    assert np.abs(theta[mask]).max() <= 30.0 + 1e-9
    assert mask[np.abs(theta) < 29.5].all()
    assert camera_visible_mask(GRID, PolarConfig(), _camera(60.0), _T_ref_camera()).sum() < mask.sum()


def test_yawed_camera_moves_the_wedge_left() -> None:
    polar = PolarConfig()
    level = camera_visible_mask(GRID, polar, _camera(60.0), _T_ref_camera())
    yawed = camera_visible_mask(GRID, polar, _camera(60.0), _T_ref_camera(yaw=20.0))
    theta = _azimuth_deg()
    assert theta[yawed].min() >= -10.0 - 1e-9 and theta[yawed].max() <= 48.0
    assert yawed[(theta > -9.5) & (theta < 47.5) & sector_mask(GRID, polar)].all()
    _, y = cell_centres(GRID)
    assert y[yawed].mean() > y[level].mean() + 1.0  # +y is left


def test_camera_offset_moves_the_apex() -> None:
    mask = camera_visible_mask(GRID, WIDE, _camera(60.0), _T_ref_camera(position=(-1.0, 0.5, 0.3)))
    theta = _azimuth_deg(origin=(-1.0, 0.5))
    assert np.abs(theta[mask]).max() <= 30.0 + 1e-9 and mask[np.abs(theta) < 29.5].all()


def test_pitched_camera_footprint_widens_by_its_lower_corners() -> None:
    info = _camera(60.0)
    mask = camera_visible_mask(GRID, WIDE, info, _T_ref_camera(pitch=30.0))
    # A lower image corner (tan 30, tan(vfov/2), 1) pitched down 30 deg points horizontally at
    # atan(tan 30 / (cos 30 - tan(vfov/2) sin 30)).
    tan_half_v = (info.height / 2) / info.K[1, 1]
    edge = np.degrees(np.arctan(np.tan(np.radians(30)) /
                                (np.cos(np.radians(30)) - tan_half_v * np.sin(np.radians(30)))))
    theta = _azimuth_deg()
    assert edge == pytest.approx(41.63, abs=0.01)
    assert np.abs(theta[mask]).max() <= edge + 1e-9
    assert mask[np.abs(theta) < edge - 0.5].all()


def test_rolled_camera_turns_its_vertical_fov_horizontal() -> None:
    info = _camera(60.0)
    mask = camera_visible_mask(GRID, WIDE, info, _T_ref_camera(roll=90.0))
    half_v = np.degrees(np.arctan((info.height / 2) / info.K[1, 1]))
    theta = _azimuth_deg()
    assert np.abs(theta[mask]).max() <= half_v + 1e-9 and mask[np.abs(theta) < half_v - 0.5].all()


def test_camera_looking_down_sees_its_footprint_in_a_height_band() -> None:
    """Straight down from (3, 0, 0) onto a seabed 2 m below: a 2 tan(30) x 2 tan(vfov/2) box."""
    info = _camera(60.0)
    pose = _T_ref_camera(pitch=90.0, position=(3.0, 0.0, 0.0))
    mask = camera_visible_mask(GRID, WIDE, info, pose, z_range=(-2.0, 0.0))
    half_across = 2.0 * np.tan(np.radians(30))  # image x = -y
    half_along = 2.0 * (info.height / 2) / info.K[1, 1]  # image y = -x after the pitch
    x, y = cell_centres(GRID)
    inside = (np.abs(x - 3.0) <= half_along) & (np.abs(y) <= half_across)
    clear = (np.abs(np.abs(x - 3.0) - half_along) > 1e-6) & (np.abs(np.abs(y) - half_across) > 1e-6)
    np.testing.assert_array_equal(mask[clear], inside[clear])
    # Unbounded below, the same camera sees every horizontal direction.
    np.testing.assert_array_equal(camera_visible_mask(GRID, WIDE, info, pose), sector_mask(GRID, WIDE))


def test_camera_looking_backwards_sees_nothing_in_front() -> None:
    mask = camera_visible_mask(GRID, PolarConfig(), _camera(60.0), _T_ref_camera(yaw=180.0))
    assert not mask.any()


def test_bad_camera_inputs_are_refused() -> None:
    with pytest.raises(StageError, match="T_ref_camera"):
        camera_visible_mask(GRID, WIDE, _camera(), np.eye(3))
    bad = CameraInfo(stamp_ns=0, frame_id="cam", width=0, height=480, K=np.eye(3), D=np.zeros(5))
    with pytest.raises(StageError, match="'cam'"):
        camera_visible_mask(GRID, WIDE, bad, _T_ref_camera())
