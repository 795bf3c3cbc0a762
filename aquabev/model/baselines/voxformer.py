"""VoxFormer (Li et al., CVPR 2023), transferred to one camera and a 2-D BEV output.

Kept: the two stages. Stage 1, class-agnostic query proposal: a depth estimate lifts the
image into a coarse occupancy of the volume, and the most likely occupied voxels become the
queries. Stage 2: only the proposed voxels' queries read the image, by deformable
cross-attention around their projected centres (K and T); every other voxel holds a learned
mask token; MAE-like self-attention over the 3-D volume then completes the scene
(``num_cross_layers`` layers of 3 x 3 x 3 neighbourhood attention, VoxFormer's deformable
self-attention reduced to the voxel's real neighbourhood); a per-voxel head.
Changed: stage 1's depth comes from a small depth-bin head (lift-splat, ``lift_splat.LiftSplat``, as OccFormer's)
trained end to end through stage 1's own occupancy loss (masked BCE of its max-over-z BEV on
max-pooled targets; there is no depth ground truth and no pretrained depth network), and the
proposals are the top ``num_proposals`` voxels by stage-1 score (a fixed count, so batches
stack). Dropped: the temporal variant (VoxFormer-T), the semantic classes.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ...geometry import CameraGeometry
from ...hparams import VoxFormerParams
from ...losses import masked_bce
from ..interface import BevOutput
from ..lifting import DeformableSampler
from ..registry import register_variant
from .common import (
    ChannelNorm3d,
    ConvBlock3d,
    ProjectionBaseline,
    VoxelHead,
    fused_feature_map,
    image_feature_maps,
    pooled_targets,
    sincos_features,
)
from .lift_splat import lift_splat_for


class NeighbourhoodAttention3d(nn.Module):
    """Every voxel attends to its 3 x 3 x 3 neighbourhood (zero-padded at the volume's faces,
    which are masked out of the softmax)."""

    OFFSETS = tuple((dz, dx, dy) for dz in (-1, 0, 1) for dx in (-1, 0, 1) for dy in (-1, 0, 1))

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.norm = ChannelNorm3d(dim)
        self.qkv = nn.Conv3d(dim, 3 * dim, 1)
        self.out = nn.Conv3d(dim, dim, 1)
        self.ffn = nn.Sequential(nn.Conv3d(dim, 2 * dim, 1), nn.GELU(), nn.Conv3d(2 * dim, dim, 1))
        self.norm2 = ChannelNorm3d(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, nz, nx, ny = x.shape
        h = self.norm(x)
        q, k, v = self.qkv(h).chunk(3, dim=1)
        q = q.view(b, self.heads, c // self.heads, nz, nx, ny) * (c // self.heads) ** -0.5
        k, v = (F.pad(t, (1, 1, 1, 1, 1, 1)).view(b, self.heads, c // self.heads, nz + 2, nx + 2, ny + 2) for t in (k, v))
        inside = F.pad(x.new_ones(1, 1, nz, nx, ny), (1, 1, 1, 1, 1, 1))[0, 0]
        shifted = [(1 + dz, 1 + dx, 1 + dy) for dz, dx, dy in self.OFFSETS]
        crop = lambda t, z, i, j: t[..., z:z + nz, i:i + nx, j:j + ny]  # noqa: E731
        scores = torch.stack([(q * crop(k, *s)).sum(2) for s in shifted], 2)  # (B, heads, 27, Z, X, Y)
        mask = torch.stack([crop(inside, *s) for s in shifted])  # (27, Z, X, Y)
        weights = scores.masked_fill(mask == 0, float("-inf")).softmax(2)
        y = sum(weights[:, :, n:n + 1] * crop(v, *s) for n, s in enumerate(shifted))
        x = x + self.out(y.reshape(b, c, nz, nx, ny))
        return x + self.ffn(self.norm2(x))


class VoxFormer(ProjectionBaseline):
    def __init__(self, cfg, grid, polar, image_size) -> None:
        super().__init__(cfg, grid, polar, image_size)
        hp: VoxFormerParams = cfg.params
        c = cfg.embed_dim
        self.register_voxel_centres(hp.height_bins)
        self.register_buffer("position", sincos_features(self.centres, c, scale=1.0), persistent=False)
        self.num_proposals = min(hp.num_proposals, self.centres.shape[0])
        # Stage 1: depth -> lifted volume -> class-agnostic occupancy.
        self.lift = lift_splat_for(self, c)
        self.stage1 = nn.Sequential(ConvBlock3d(c), VoxelHead(c))
        # Stage 2.
        self.voxel_queries = nn.Parameter(torch.randn(self.centres.shape[0], c) * 0.02)
        self.mask_token = nn.Parameter(torch.zeros(c))
        levels = len(cfg.feature_levels)
        self.cross_attn = nn.ModuleList(DeformableSampler(c, cfg.num_heads, levels, 1, hp.num_points)
                                        for _ in range(cfg.num_cross_layers))
        self.cross_norm = nn.ModuleList(nn.LayerNorm(c) for _ in range(cfg.num_cross_layers))
        self.self_attn = nn.Sequential(*(NeighbourhoodAttention3d(c, cfg.num_heads) for _ in range(cfg.num_cross_layers)))
        self.head = VoxelHead(c)
        self.aux_weight = hp.aux_weight

    def reference_points(self) -> torch.Tensor:
        return self.centres[:, None]

    def proposals(self, features: list[torch.Tensor], geometry: CameraGeometry) -> tuple[torch.Tensor, torch.Tensor]:
        """Stage 1: voxel occupancy logits ``(B, Z, X, Y)`` and the proposed voxels ``(B, k)``."""
        volume, _ = self.lift(fused_feature_map(features), geometry)
        block, head = self.stage1
        occupancy = head.voxel_logits(block(volume))
        top = occupancy.detach().flatten(1).topk(self.num_proposals, dim=1).indices
        return occupancy, top

    def bev_logits(self, images: torch.Tensor, geometry: CameraGeometry):
        features = image_feature_maps(self.encoder, images)
        occupancy, top = self.proposals(features, geometry)
        b, c = images.shape[0], self.voxel_queries.shape[1]
        q = self.voxel_queries[top]  # (B, k, C)
        pos = self.position[top]
        uv, valid = self.project(self.centres[top], geometry)
        for attn, norm in zip(self.cross_attn, self.cross_norm, strict=True):
            q = norm(q + attn(q + pos, uv[:, :, None], valid[:, :, None], features))
        volume = (self.mask_token + self.position).unsqueeze(0).repeat(b, 1, 1)
        volume = volume.scatter(1, top[..., None].expand(-1, -1, c), q + pos)
        volume = volume.transpose(1, 2).reshape(b, c, *self.volume_shape)
        return self.head(self.self_attn(volume)), {"stage1": occupancy.amax(dim=1)}

    def auxiliary_losses(self, output: BevOutput, target: torch.Tensor, weight: torch.Tensor
                         ) -> dict[str, tuple[float, torch.Tensor]]:
        t, w = pooled_targets(target, weight, self.stride)
        return {"stage1": (self.aux_weight, masked_bce(output.aux["stage1"], t, w))}


@register_variant("voxformer", "VoxFormer")
def _build(cfg, grid, polar, image_size):
    return VoxFormer(cfg, grid, polar, image_size)
