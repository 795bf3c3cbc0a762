"""Rigid-body helpers. Rotations go through ``rotations`` (scipy's formulas in numpy, without
importing scipy).

Naming: ``T_a_b`` is a (4, 4) float64 homogeneous transform mapping points expressed in frame
``b`` into frame ``a``, so ``points_a = transform_points(T_a_b, points_b)`` and
``T_a_c = T_a_b @ T_b_c``. Quaternions are ``(x, y, z, w)``.
"""

from __future__ import annotations

import numpy as np

from .records import PoseSample, Transform
from .rotations import matrix_to_quat, quat_to_matrix


def make_transform(translation: np.ndarray, rotation_xyzw: np.ndarray) -> np.ndarray:
    """(3,), (4,) -> (4, 4) float64 ``T_parent_child``."""
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(rotation_xyzw)
    T[:3, 3] = np.asarray(translation, dtype=np.float64)
    return T


def transform_of(record: Transform | PoseSample) -> np.ndarray:
    """The (4, 4) matrix of a ``Transform`` or ``PoseSample`` record."""
    return make_transform(record.translation, record.rotation)


def split_transform(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(4, 4) -> translation (3,), quaternion (4,) xyzw with w >= 0 (canonical sign)."""
    q = matrix_to_quat(T[:3, :3])
    if q[3] < 0:
        q = -q
    return T[:3, 3].copy(), q


def split_transforms(Ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) -> translations (N, 3), quaternions (N, 4) xyzw with w >= 0, in one call."""
    q = matrix_to_quat(Ts[:, :3, :3])
    q[q[:, 3] < 0] *= -1
    return Ts[:, :3, 3].copy(), q


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform, without a general matrix inverse."""
    R, t = T[:3, :3], T[:3, 3]
    Ti = np.eye(4)
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ t
    return Ti


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply (4, 4) ``T`` to (N, 3) points; returns (N, 3) in the points' float dtype."""
    R = T[:3, :3].astype(points.dtype, copy=False)
    t = T[:3, 3].astype(points.dtype, copy=False)
    return points @ R.T + t


def rpy_to_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Fixed-axis roll/pitch/yaw in radians (ROS convention) -> quaternion (4,) xyzw."""
    from scipy.spatial.transform import Rotation  # only for a definition's rpy transforms

    return Rotation.from_euler("xyz", [roll, pitch, yaw]).as_quat()


def flu_reference_rotation(T_base_sensor: np.ndarray) -> np.ndarray:
    """Rotation (4, 4) ``T_sensor_ref`` that turns a sensor frame into REP-103 axes.

    The reference (BEV) frame has its origin at the sensor, x forward and z up. Drivers such as
    the Water Linked one publish x forward, y right, z down; the TF chain says so through the
    180 deg roll of ``base_link -> sonar_link``. We read that from the chain instead of
    hard-coding it: if the sensor's z axis points down in the (REP-103) base frame, the
    reference frame is the sensor frame rolled by 180 deg about its x axis; otherwise it is the
    sensor frame itself.
    """
    z_of_sensor_in_base = T_base_sensor[:3, 2]
    T = np.eye(4)
    if z_of_sensor_in_base[2] < 0:
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    return T
