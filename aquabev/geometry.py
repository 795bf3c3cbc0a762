"""Camera geometry as the models see it: intrinsics at the model's input size and the camera's
pose in the BEV reference frame, per sample.

Conventions (one for the loader, the visible mask and every projection):

- Pixel centres are integers, as in OpenCV, ROS ``CameraInfo`` and the simulator: pixel k is
  centred at u = k and covers [k - 0.5, k + 0.5), so the image spans ``[-0.5, W - 0.5]``
  (``uscenes_tools.masks.camera_visible_mask`` uses the same extent). Resizing an image by
  ``s`` (``cv2.resize`` aligns pixel centres) maps u to ``s (u + 0.5) - 0.5``: ``fx -> s fx``,
  ``cx -> s (cx + 0.5) - 0.5``. ``F.grid_sample(align_corners=False)`` addresses the extent by
  ``x_n = 2 (u + 0.5) / W - 1``. Mirroring maps column k to ``W - 1 - k``.
- No distortion past the loader: the loader undistorts every image to its own K (one remap
  per camera, ``undistort_maps``), so the pinhole ``u = fx x / z + cx`` is exact for the image
  the model gets, and it is the pinhole the visible mask was computed with.
- The optical frame is OpenCV's (x right, y down, z forward); the reference frame REP-103
  (x forward, y left, z up, origin at the sonar).

This module imports only numpy, OpenCV and torch (the GPU machine has no data stack).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

MIN_DEPTH_M = 1e-3  # points nearer than this in front of the camera count as behind it


@dataclass(frozen=True)
class CameraGeometry:
    """The geometry of a batch: ``K`` ``(B, 3, 3)`` at the model's input size (pixels span
    ``[0, W] x [0, H]``) and ``T_ref_camera`` ``(B, 4, 4)`` (optical frame -> BEV frame)."""

    K: torch.Tensor
    T_ref_camera: torch.Tensor

    def to(self, device: torch.device | str) -> CameraGeometry:
        return CameraGeometry(self.K.to(device, torch.float32), self.T_ref_camera.to(device, torch.float32))

    def __len__(self) -> int:
        return int(self.K.shape[0])

    def camera_from_ref(self) -> torch.Tensor:
        """``(B, 4, 4)`` ``T_camera_ref`` (rigid inverse; exact, no general matrix inverse)."""
        R, t = self.T_ref_camera[:, :3, :3], self.T_ref_camera[:, :3, 3:]
        out = torch.zeros_like(self.T_ref_camera)
        out[:, :3, :3] = R.transpose(1, 2)
        out[:, :3, 3:] = -R.transpose(1, 2) @ t
        out[:, 3, 3] = 1.0
        return out

    def index(self, which: torch.Tensor) -> CameraGeometry:
        return CameraGeometry(self.K[which], self.T_ref_camera[which])

    @classmethod
    def stack(cls, K: np.ndarray, T_ref_camera: np.ndarray) -> CameraGeometry:
        return cls(torch.as_tensor(np.asarray(K), dtype=torch.float32),
                   torch.as_tensor(np.asarray(T_ref_camera), dtype=torch.float32))


def rescale_intrinsics(K: np.ndarray, from_wh: tuple[int, int], to_wh: tuple[int, int]) -> np.ndarray:
    """K of an image of size ``from_wh`` -> K of the same image resized to ``to_wh`` (W, H).

    Integer pixel centres: ``u' + 0.5 = s (u + 0.5)``, so the principal point moves by
    ``(s - 1) / 2`` besides scaling (a skew scales with ``sx``).
    """
    sx, sy = to_wh[0] / from_wh[0], to_wh[1] / from_wh[1]
    K2 = np.diag([sx, sy, 1.0]) @ np.asarray(K, dtype=np.float64)
    K2[0, 2] += 0.5 * (sx - 1.0)
    K2[1, 2] += 0.5 * (sy - 1.0)
    return K2


# Mirrors of the flip: u -> W - 1 - u in the image is x -> -x in the optical frame; y -> -y in the BEV.
_FLIP_CAMERA = np.diag([-1.0, 1.0, 1.0, 1.0])
_FLIP_BEV = np.diag([1.0, -1.0, 1.0, 1.0])


def flip_geometry(K: np.ndarray, T_ref_camera: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """The geometry of the BEV flip (image mirrored along u, BEV along y).

    A point p of the flipped world is ``F_bev p`` of the original; its pixel in the mirrored
    image is ``W - 1 - u`` (integer pixel centres: column k becomes column W - 1 - k). With
    ``c = T_camera_ref F_bev p'`` the original camera coordinates,
    ``W - 1 - u = fx (-c_x) / c_z + (W - 1 - cx)``: the flipped camera is ``F_cam c`` with
    ``cx' = W - 1 - cx``. So ``T'_ref_camera = F_bev T_ref_camera F_cam`` (still a rotation:
    two reflections) and ``K'`` is K with ``cx -> W - 1 - cx`` (a skew would change sign too).
    """
    K2 = np.asarray(K, dtype=np.float64).copy()
    K2[0, 2] = width - 1.0 - K2[0, 2]
    K2[0, 1] = -K2[0, 1]
    return K2, _FLIP_BEV @ np.asarray(T_ref_camera, dtype=np.float64) @ _FLIP_CAMERA


def project_points(points_ref: torch.Tensor, geometry: CameraGeometry, image_size: tuple[int, int],
                   min_depth: float = MIN_DEPTH_M) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Reference-frame points -> normalised image coordinates, in-view mask and depth.

    ``points_ref`` ``(N, 3)`` (shared by the batch) or ``(B, N, 3)``; ``image_size`` (H, W) of
    the model input that ``geometry.K`` refers to. Returns ``uv`` ``(B, N, 2)`` in
    ``grid_sample`` convention (x = column, y = row, -1 / +1 the image edges), ``in_view``
    ``(B, N)`` bool (in front of the camera and inside the image) and the camera depth
    ``(B, N)``. Points behind the camera are masked *before* the division: their depth is
    replaced by 1 so that no inf / NaN (nor a mirrored, in-image looking point) reaches a
    sampler, and their ``uv`` is pushed far outside the image (grid_sample then reads zeros).
    """
    b = len(geometry)
    pts = points_ref.to(geometry.K.dtype)
    if pts.dim() == 2:
        pts = pts.unsqueeze(0).expand(b, -1, -1)
    T = geometry.camera_from_ref()
    cam = pts @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
    depth = cam[..., 2]
    front = depth > min_depth
    safe = torch.where(front, depth, torch.ones_like(depth))
    pix = cam @ geometry.K.transpose(1, 2)
    u, v = pix[..., 0] / safe, pix[..., 1] / safe
    h, w = image_size
    uv = torch.stack([2 * (u + 0.5) / w - 1, 2 * (v + 0.5) / h - 1], dim=-1)
    inside = (uv.abs() <= 1).all(dim=-1)
    in_view = front & inside
    uv = torch.where(front[..., None], uv, torch.full_like(uv, -2.0))
    return uv, in_view, depth


def normalised_to_pixels(uv: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    """Inverse of the ``grid_sample`` normalisation: ``(..., 2)`` -> pixels (u, v)."""
    h, w = image_size
    return torch.stack([(uv[..., 0] + 1) * w / 2 - 0.5, (uv[..., 1] + 1) * h / 2 - 0.5], dim=-1)


def unproject_pixels(uv_pixels: torch.Tensor, depth: torch.Tensor, geometry: CameraGeometry) -> torch.Tensor:
    """Pixels ``(P, 2)`` at camera depths ``(D,)`` -> reference-frame points ``(B, D, P, 3)``
    (the frustum of lift-splat methods; the inverse of ``project_points``)."""
    ones = torch.ones_like(uv_pixels[:, :1])
    rays = torch.cat([uv_pixels, ones], dim=1).to(geometry.K.dtype)  # (P, 3) homogeneous pixels
    cam_dirs = rays @ torch.linalg.inv(geometry.K).transpose(1, 2)  # (B, P, 3), z = 1
    cam = depth.view(1, -1, 1, 1).to(cam_dirs.dtype) * cam_dirs[:, None]  # (B, D, P, 3)
    R, t = geometry.T_ref_camera[:, :3, :3], geometry.T_ref_camera[:, :3, 3]
    return cam @ R[:, None].transpose(2, 3) + t[:, None, None]


def undistort_maps(K: np.ndarray, D: np.ndarray, model: str, size_wh: tuple[int, int]
                   ) -> tuple[np.ndarray, np.ndarray] | None:
    """``cv2.remap`` maps that undistort an image of ``size_wh`` to the pinhole of its own K;
    None when the camera has no distortion (the remap would be the identity).

    ``model``: "plumb_bob" / "rational_polynomial" (OpenCV's radial-tangential model, zero
    padded coefficients are neutral), "equidistant" (fisheye, first four coefficients), or ""
    (none).
    """
    D = np.asarray(D, dtype=np.float64)
    if not model or not np.any(D):
        return None
    K = np.asarray(K, dtype=np.float64)
    if model == "equidistant":
        return cv2.fisheye.initUndistortRectifyMap(K, D[:4], np.eye(3), K, size_wh, cv2.CV_32FC1)
    return cv2.initUndistortRectifyMap(K, D, np.eye(3), K, size_wh, cv2.CV_32FC1)


# Optical frame (x right, y down, z forward) in the REP-103 reference frame (x fwd, y left, z up).
R_REF_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def pinhole_camera(image_size: tuple[int, int], hfov_deg: float = 80.0, pitch_deg: float = 14.0,
                   position: tuple[float, float, float] = (-0.1, 0.0, 0.3)) -> tuple[np.ndarray, np.ndarray]:
    """(K, T_ref_camera) of a forward camera pitched down by ``pitch_deg`` at ``position`` in
    the BEV frame, principal point at the image centre ((W - 1) / 2 with integer pixel
    centres): the demo rig's kind of camera (above
    and a little behind the sonar), for synthetic batches (benchmarks, GPU check, tests)."""
    h, w = image_size
    f = 0.5 * w / np.tan(np.radians(hfov_deg) / 2)
    K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    p = np.radians(pitch_deg)  # about the reference y axis; positive looks down
    R_pitch = np.array([[np.cos(p), 0.0, np.sin(p)], [0.0, 1.0, 0.0], [-np.sin(p), 0.0, np.cos(p)]])
    T = np.eye(4)
    T[:3, :3] = R_pitch @ R_REF_OPTICAL
    T[:3, 3] = position
    return K, T


def synthetic_geometry(batch: int, image_size: tuple[int, int], **camera) -> CameraGeometry:
    """``batch`` copies of ``pinhole_camera(image_size, **camera)``."""
    K, T = pinhole_camera(image_size, **camera)
    return CameraGeometry.stack(np.tile(K, (batch, 1, 1)), np.tile(T, (batch, 1, 1)))
