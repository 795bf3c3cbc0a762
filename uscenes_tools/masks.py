"""BEV masks: polar-sector validity and camera visibility, per cell of a ``GridConfig`` grid.

All masks are (X, Y) bool arrays in the reference frame (REP-103: x forward, y left, z up,
origin at the sonar), cell (i, j) tested at its centre ``(x_min + (i + 0.5) res,
y_min + (j + 0.5) res)``. The observation mask is ``raycast.BevGrid.observed``.
"""

from __future__ import annotations

import numpy as np

from .config import GridConfig, PolarConfig
from .errors import StageError
from .records import CameraInfo


def cell_centres(grid: GridConfig) -> tuple[np.ndarray, np.ndarray]:
    """x and y of every cell centre, each (X, Y) float64 (i along x, j along y)."""
    nx, ny = grid.shape
    x = grid.x_min + (np.arange(nx) + 0.5) * grid.resolution
    y = grid.y_min + (np.arange(ny) + 0.5) * grid.resolution
    xx, yy = np.meshgrid(x, y, indexing="ij")
    return xx, yy


def sector_mask(grid: GridConfig, polar: PolarConfig) -> np.ndarray:
    """(X, Y) bool: r in [range_min, range_max] and |theta| <= azimuth_max_deg, both inclusive.

    ``theta = atan2(y, x)`` (positive to the left), ``r = hypot(x, y)``, about the sonar origin.
    """
    x, y = cell_centres(grid)
    r = np.hypot(x, y)
    theta_deg = np.degrees(np.arctan2(y, x))
    in_range = (r >= polar.range_min) & (r <= polar.range_max)
    return in_range & (np.abs(theta_deg) <= polar.azimuth_max_deg)


def camera_visible_mask(
    grid: GridConfig,
    polar: PolarConfig,
    camera_info: CameraInfo,
    T_ref_camera: np.ndarray,
    z_range: tuple[float, float] | None = None,
) -> np.ndarray:
    """(X, Y) bool: cells in the camera's horizontal field of view, within the polar sector.

    A cell is visible when the vertical line through its centre meets the camera's view
    frustum: the undistorted pinhole of ``camera_info`` (K, width, height; integer pixel
    centres as in OpenCV and ROS, so the image spans [-0.5, width - 0.5] x
    [-0.5, height - 0.5], as ``CameraInfo.horizontal_fov_rad`` assumes),
    optical axis = camera z, image x = camera x (OpenCV / ROS optical frame). That is the
    frustum projected onto the horizontal plane of the reference frame. For a level camera it
    is exactly the wedge between the two horizontal FOV edge rays, apex at the projected camera
    centre; a pitched camera widens it (its lower corners look further sideways), a rolled one
    turns part of the vertical FOV into horizontal coverage, a camera looking down sees
    around its own position. ``z_range`` (metres, reference frame) optionally limits the
    vertical line to a height band, e.g. between seabed and surface.

    T_ref_camera: (4, 4) float64 ``T_ref_camera`` (camera optical frame -> reference frame).
    """
    R, t = _checked_pose(T_ref_camera)
    bounds = _image_bounds(camera_info)
    x, y = cell_centres(grid)
    # Points of the vertical line in the camera frame: q(z) = a + z * b, b = R^T e_z.
    rel = np.stack([x - t[0], y - t[1], np.full_like(x, -t[2])], axis=-1)
    a = rel @ R  # (X, Y, 3) = R^T rel per cell
    b = R[2, :]
    lower = np.full(x.shape, -np.inf)
    upper = np.full(x.shape, np.inf)
    feasible = np.ones(x.shape, dtype=bool)
    for alpha, beta in _frustum_constraints(a, b, bounds, z_range):
        _intersect(alpha, beta, lower, upper, feasible)
    return feasible & (lower <= upper) & sector_mask(grid, polar)


def _frustum_constraints(a, b, bounds, z_range):
    """Constraints ``alpha + beta z >= 0`` (alpha (X, Y), beta scalar) of a point in the frustum.

    q_z > 0 (in front; kept strict by a tiny margin) and x_lo q_z <= q_x <= x_hi q_z,
    y_lo q_z <= q_y <= y_hi q_z in normalised image coordinates.
    """
    x_lo, x_hi, y_lo, y_hi = bounds
    qx, qy, qz = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b
    yield qz - 1e-9, bz
    yield qx - x_lo * qz, bx - x_lo * bz
    yield x_hi * qz - qx, x_hi * bz - bx
    yield qy - y_lo * qz, by - y_lo * bz
    yield y_hi * qz - qy, y_hi * bz - by
    if z_range is not None:
        z_lo, z_hi = z_range
        yield np.full(qz.shape, -float(z_lo)), 1.0
        yield np.full(qz.shape, float(z_hi)), -1.0


def _intersect(alpha, beta, lower, upper, feasible) -> None:
    """Narrow the interval [lower, upper] of z by ``alpha + beta z >= 0`` (in place)."""
    if beta > 0.0:
        np.maximum(lower, -alpha / beta, out=lower)
    elif beta < 0.0:
        np.minimum(upper, -alpha / beta, out=upper)
    else:
        feasible &= alpha >= 0.0


def _image_bounds(info: CameraInfo) -> tuple[float, float, float, float]:
    """Normalised image extent (x_lo, x_hi, y_lo, y_hi) of the undistorted pinhole: the outer
    edges of the first and last pixels, at -0.5 and width - 0.5 (integer pixel centres)."""
    K = np.asarray(info.K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise StageError(f"camera_info {info.frame_id!r}: expected a finite (3, 3) K, got {K.shape}")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (fx > 0 and fy > 0) or info.width <= 0 or info.height <= 0:
        raise StageError(
            f"camera_info {info.frame_id!r}: expected fx, fy > 0 and a positive image size, "
            f"got fx={fx}, fy={fy}, {info.width} x {info.height}"
        )
    return ((-0.5 - cx) / fx, (info.width - 0.5 - cx) / fx, (-0.5 - cy) / fy, (info.height - 0.5 - cy) / fy)


def _checked_pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise StageError(f"T_ref_camera: expected a finite (4, 4) transform, got shape {T.shape}")
    return T[:3, :3], T[:3, 3]
