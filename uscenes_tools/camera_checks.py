"""The checks of camera geometry that both the build and ``validate`` apply: one definition.

The build refuses what validate would reject (a camera_info with absurd intrinsics, a
transform that is not rigid: left out, with the log, topic and time, so their frames drop
instead of reaching a store marked complete), and validate rejects stores written otherwise.
"""

from __future__ import annotations

import numpy as np

RIGID_TOLERANCE = 1e-6  # |R R^T - I| of a rotation (float64 products of unit quaternions)
QUATERNION_TOLERANCE = 1e-2  # | |q| - 1 | a driver's rounding may leave (normalised on use)


def rigid_transforms(T: np.ndarray) -> np.ndarray:
    """(N,) bool: which of (N, 4, 4) ``T`` are finite rigid transforms (orthonormal R, det +1)."""
    R = T[:, :3, :3]
    finite = np.isfinite(T).all(axis=(1, 2))
    with np.errstate(invalid="ignore"):
        orthonormal = np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2)) < RIGID_TOLERANCE
        proper = np.linalg.det(np.where(finite[:, None, None], R, np.eye(3))) > 0
    return finite & orthonormal & proper & np.all(np.abs(T[:, 3] - [0, 0, 0, 1]) < 1e-12, axis=1)


def intrinsics_problem(K: np.ndarray, D: np.ndarray, width: int, height: int) -> str:
    """What is wrong with a stored camera (``""`` when nothing): finite K and D, fx, fy > 0, the
    principal point inside the ``width x height`` image."""
    if not (np.isfinite(K).all() and np.isfinite(D).all()):
        return "camera_K or camera_D is not finite"
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (fx > 0 and fy > 0):
        return f"focal lengths fx={fx}, fy={fy} must be > 0"
    if not (0 <= cx <= width and 0 <= cy <= height):
        return f"principal point ({cx:.1f}, {cy:.1f}) outside the {width} x {height} image"
    if np.any(K[2] != [0, 0, 1]) or K[1, 0] != 0:
        return "camera_K is not a pinhole matrix (K[1, 0] = 0, K[2] = (0, 0, 1))"
    return ""


def transform_problem(translation: np.ndarray, rotation_xyzw: np.ndarray) -> str:
    """What keeps a TF transform from being rigid (``""`` when nothing): finite values and a
    unit quaternion (within ``QUATERNION_TOLERANCE``; tf2 normalises what is close)."""
    if not (np.isfinite(translation).all() and np.isfinite(rotation_xyzw).all()):
        return "translation or rotation is not finite"
    norm = float(np.linalg.norm(rotation_xyzw))
    if abs(norm - 1.0) > QUATERNION_TOLERANCE:
        return f"rotation quaternion of norm {norm:.3g}, not a unit quaternion"
    return ""
