"""Lift-splat (Philion & Fidler, ECCV 2020) as OccFormer and VoxFormer's stage 1 use it: a
depth distribution over ``depth_bins`` per image-feature pixel, conditioned on the camera
(the BEVDepth-style camera-aware depth net: the intrinsics and the camera pose scale the
features' channels before the depth and context heads), and the outer product of depth and
context features splatted into the voxels of the BEV volume (sum pooling by ``index_add_``,
not the CUDA bev-pool kernel).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ...geometry import CameraGeometry, unproject_pixels
from ..lifting import record
from .common import ProjectionBaseline


def camera_vector(geometry: CameraGeometry, image_size: tuple[int, int]) -> torch.Tensor:
    """``(B, 16)``: fx / W, fy / H, cx / W, cy / H, the camera rotation and position in the BEV
    frame (what the camera-aware depth net is conditioned on)."""
    h, w = image_size
    K, T = geometry.K, geometry.T_ref_camera
    intr = torch.stack([K[:, 0, 0] / w, K[:, 1, 1] / h, K[:, 0, 2] / w, K[:, 1, 2] / h], -1)
    return torch.cat([intr, T[:, :3, :3].flatten(1), T[:, :3, 3]], -1)


class LiftSplat(nn.Module):
    """Image features ``(B, C, h, w)`` -> voxel features ``(B, C, Z, X, Y)`` by a depth
    distribution over ``depth_bins`` per feature pixel, camera-conditioned."""

    def __init__(self, dim: int, depth_bins: int, depth_range: tuple[float, float], image_size: tuple[int, int],
                 volume: tuple[int, int, int], origin: tuple[float, float, float], voxel: tuple[float, float, float]
                 ) -> None:
        super().__init__()
        self.image_size, self.volume, self.depth_bins = image_size, volume, depth_bins
        self.register_buffer("origin", torch.tensor(origin), persistent=False)
        self.register_buffer("voxel", torch.tensor(voxel), persistent=False)
        step = (depth_range[1] - depth_range[0]) / depth_bins
        self.register_buffer("depths", depth_range[0] + (torch.arange(depth_bins) + 0.5) * step, persistent=False)
        self.camera_mlp = nn.Sequential(nn.Linear(16, dim), nn.GELU(), nn.Linear(dim, dim))
        self.depth_net = nn.Sequential(nn.Conv2d(dim, dim, 3, padding=1), nn.GELU(), nn.Conv2d(dim, depth_bins + dim, 1))

    def frustum(self, shape: tuple[int, int], geometry: CameraGeometry) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixels of the feature map's cell centres in input pixels ``(P, 2)`` and their points
        at every depth bin in the BEV frame ``(B, D, P, 3)``."""
        (h, w), (H, W) = shape, self.image_size
        # A feature cell spans H / h input pixels; its centre in integer-centred pixels.
        v, u = torch.meshgrid((torch.arange(h, device=self.depths.device) + 0.5) * H / h - 0.5,
                              (torch.arange(w, device=self.depths.device) + 0.5) * W / w - 0.5, indexing="ij")
        pixels = torch.stack([u.flatten(), v.flatten()], -1)
        return pixels, unproject_pixels(pixels, self.depths, geometry)

    def voxel_index(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat voxel index (z, x, y order) of points ``(..., 3)`` and whether it is inside."""
        nz, nx, ny = self.volume
        ijk = torch.floor((points - self.origin) / self.voxel).long()  # (x, y, z) indices
        inside = (ijk[..., 0] >= 0) & (ijk[..., 0] < nx) & (ijk[..., 1] >= 0) & (ijk[..., 1] < ny) & \
            (ijk[..., 2] >= 0) & (ijk[..., 2] < nz)
        return (ijk[..., 2] * nx + ijk[..., 0]) * ny + ijk[..., 1], inside

    def forward(self, feature: torch.Tensor, geometry: CameraGeometry) -> tuple[torch.Tensor, torch.Tensor]:
        """Voxel features ``(B, C, Z, X, Y)`` and the depth distribution ``(B, D, h, w)``."""
        b, c, h, w = feature.shape
        scaled = feature * torch.sigmoid(self.camera_mlp(camera_vector(geometry, self.image_size)))[:, :, None, None]
        out = self.depth_net(scaled)
        depth = out[:, : self.depth_bins].softmax(1)
        context = out[:, self.depth_bins:]
        pixels, points = self.frustum((h, w), geometry)
        record("splat_pixels", pixels)
        record("splat_points", points)
        lifted = depth.flatten(2)[..., None] * context.flatten(2).transpose(1, 2)[:, None]  # (B, D, P, C)
        index, inside = self.voxel_index(points)
        voxels = math.prod(self.volume)
        flat = (index + torch.arange(b, device=index.device).view(b, 1, 1) * voxels)[inside]
        pooled = lifted.new_zeros(b * voxels, c).index_add_(0, flat, lifted[inside])
        return pooled.view(b, *self.volume, c).permute(0, 4, 1, 2, 3), depth


def lift_splat_for(model: ProjectionBaseline, feature_dim: int) -> LiftSplat:
    """The ``LiftSplat`` of ``model``'s BEV volume."""
    p = model.params  # an hparams.Volume and an hparams.LiftSplatDepth: OccFormer's, VoxFormer's table
    g = model.grid_spec
    voxel = (g.resolution * model.stride, g.resolution * model.stride, (p.z_max_m - p.z_min_m) / p.height_bins)
    return LiftSplat(feature_dim, p.depth_bins, (p.depth_min_m, p.depth_max_m), model.image_size,
                     (p.height_bins, *model.bev_shape), (g.x_min, g.y_min, p.z_min_m), voxel)
