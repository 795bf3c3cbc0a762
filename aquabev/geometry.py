"""Camera geometry as the models see it: intrinsics at the model's input size and the camera's
pose in the BEV reference frame, per sample.

Conventions: ``aquabev.camera``'s docstring (integer pixel centres, the flip, no distortion past
the loader, the optical and reference frames).

This module imports only numpy, OpenCV and torch (the GPU machine has no data stack).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .camera import pinhole_camera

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
    b = geometry.K.shape[0]  # not len(): int() would fix the batch size of an exported graph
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


def pinhole_inverse(K: torch.Tensor) -> torch.Tensor:
    """``(B, 3, 3)`` inverse of pinhole intrinsics ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in
    closed form: exact for that form, and an exported ONNX graph has no general matrix inverse."""
    fx, s, cx = K[:, 0, 0], K[:, 0, 1], K[:, 0, 2]
    fy, cy = K[:, 1, 1], K[:, 1, 2]
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    rows = [torch.stack([1 / fx, -s / (fx * fy), (s * cy - cx * fy) / (fx * fy)], -1),
            torch.stack([zero, 1 / fy, -cy / fy], -1),
            torch.stack([zero, zero, one], -1)]
    return torch.stack(rows, 1)


def unproject_pixels(uv_pixels: torch.Tensor, depth: torch.Tensor, geometry: CameraGeometry) -> torch.Tensor:
    """Pixels ``(P, 2)`` at camera depths ``(D,)`` -> reference-frame points ``(B, D, P, 3)``
    (the frustum of lift-splat methods; the inverse of ``project_points``)."""
    ones = torch.ones_like(uv_pixels[:, :1])
    rays = torch.cat([uv_pixels, ones], dim=1).to(geometry.K.dtype)  # (P, 3) homogeneous pixels
    cam_dirs = rays @ pinhole_inverse(geometry.K).transpose(1, 2)  # (B, P, 3), z = 1
    cam = depth.view(1, -1, 1, 1).to(cam_dirs.dtype) * cam_dirs[:, None]  # (B, D, P, 3)
    R, t = geometry.T_ref_camera[:, :3, :3], geometry.T_ref_camera[:, :3, 3]
    return cam @ R[:, None].transpose(2, 3) + t[:, None, None]


def synthetic_geometry(batch: int, image_size: tuple[int, int], **camera) -> CameraGeometry:
    """``batch`` copies of ``pinhole_camera(image_size, **camera)``."""
    K, T = pinhole_camera(image_size, **camera)
    return CameraGeometry.stack(np.tile(K, (batch, 1, 1)), np.tile(T, (batch, 1, 1)))
