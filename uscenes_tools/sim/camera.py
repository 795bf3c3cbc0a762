"""Pinhole camera with plumb_bob distortion, as ``sensor_msgs/CameraInfo`` describes it.

The image is rendered at the *distorted* pixel grid (what the real sensor records): every
pixel's ray is found by undistorting its coordinates once per camera (OpenCV's iterative
undistortion), so that ``cv2.projectPoints`` with K and D maps a world point back onto the
pixel that sees it. Frames: ``camera_optical_frame`` is x right, y down, z forward.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from ..records import CameraInfo
from .params import RigParams

REFERENCE_WIDTH = 640.0  # principal_offset_px of the rig is given at this width


@dataclass(frozen=True)
class PinholeCamera:
    width: int
    height: int
    K: np.ndarray  # (3, 3) float64
    D: np.ndarray  # (5,) float64 plumb_bob k1, k2, t1, t2, k3

    @classmethod
    def from_rig(cls, rig: RigParams, width: int, height: int) -> PinholeCamera:
        """Square pixels, focal length from the horizontal FOV, a slightly offset centre."""
        fx = 0.5 * width / np.tan(np.deg2rad(rig.camera_hfov_deg) / 2)
        scale = width / REFERENCE_WIDTH
        cx = 0.5 * width + rig.principal_offset_px[0] * scale - 0.5
        cy = 0.5 * height + rig.principal_offset_px[1] * scale - 0.5
        K = np.array([[fx, 0.0, cx], [0.0, fx, cy], [0.0, 0.0, 1.0]])
        return cls(width, height, K, np.asarray(rig.distortion, dtype=np.float64))

    def camera_info(self, stamp_ns: int, frame_id: str) -> CameraInfo:
        P = np.zeros((3, 4))
        P[:, :3] = self.K
        return CameraInfo(stamp_ns=stamp_ns, frame_id=frame_id, width=self.width,
                          height=self.height, K=self.K.copy(), D=self.D.copy(),
                          distortion_model="plumb_bob", R=np.eye(3), P=P)

    def pixel_rays(self) -> np.ndarray:
        """(H * W, 3) float32 unit rays in the optical frame, row-major over (v, u)."""
        return _pixel_rays(self.width, self.height, tuple(self.K.ravel()), tuple(self.D))

    def project(self, points_optical: np.ndarray) -> np.ndarray:
        """(N, 3) points in the optical frame (z > 0) -> (N, 2) float64 distorted pixels."""
        p = np.asarray(points_optical, dtype=np.float64)
        x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
        xd, yd = distort(x, y, self.D)
        return np.column_stack([self.K[0, 0] * xd + self.K[0, 2], self.K[1, 1] * yd + self.K[1, 2]])


def distort(x: np.ndarray, y: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """plumb_bob (Brown-Conrady) distortion of normalised coordinates."""
    k1, k2, t1, t2, k3 = D
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * t1 * x * y + t2 * (r2 + 2 * x * x)
    yd = y * radial + t1 * (r2 + 2 * y * y) + 2 * t2 * x * y
    return xd, yd


@functools.lru_cache(maxsize=4)
def _pixel_rays(width: int, height: int, K: tuple, D: tuple) -> np.ndarray:
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pixels = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
    # The default runs 5 iterations without a convergence check: iterate to convergence.
    normalised = cv2.undistortPoints(pixels, np.array(K).reshape(3, 3), np.array(D),
                                     criteria=criteria).reshape(-1, 2)
    rays = np.column_stack([normalised, np.ones(normalised.shape[0])])
    rays = (rays / np.linalg.norm(rays, axis=1, keepdims=True)).astype(np.float32)
    rays.setflags(write=False)  # shared between calls through the cache
    return rays
