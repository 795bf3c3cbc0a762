"""OccFormer (Zhang et al., ICCV 2023), transferred to one camera and a 2-D BEV output.

Kept: lift-splat with a depth net conditioned on the camera parameters (the intrinsics and
the camera pose scale the image features' channels before the depth and context heads, as
the BEVDepth-style camera-aware depth net of OccFormer), the outer product of depth
distribution and context features splatted into the voxels of the volume (sum pooling); a
dual-path transformer encoder: per block a local path (window self-attention inside every
height slice), a global path (the BEV, collapsed over height, through dilated convolutions,
OccFormer's ASPP-like BEV path) and a learned per-voxel gate that fuses the two.
Changed: the voxel pooling is ``index_add_`` (not the CUDA bev-pool kernel); the
Mask2Former-style mask-classification decoder becomes a binary per-voxel head (one class,
occupied, needs no set of masks), collapsed to BEV by the max over z. Dropped: the depth
supervision (no depth ground truth), the multi-camera frustums and the semantic classes.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ...geometry import CameraGeometry
from ...hparams import OccFormerParams
from ..registry import register_variant
from .common import (
    ChannelNorm3d,
    ProjectionBaseline,
    VoxelHead,
    fused_feature_map,
    image_feature_maps,
)
from .lift_splat import lift_splat_for


class WindowAttention(nn.Module):
    """Self-attention inside non-overlapping ``window x window`` cells of every height slice."""

    def __init__(self, dim: int, heads: int, window: int) -> None:
        super().__init__()
        self.heads, self.window = heads, window
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, nz, nx, ny = x.shape
        s = self.window
        px, py = (-nx) % s, (-ny) % s
        x = F.pad(x, (0, py, 0, px))
        gx, gy = (nx + px) // s, (ny + py) // s
        tokens = x.view(b, c, nz, gx, s, gy, s).permute(0, 2, 3, 5, 4, 6, 1).reshape(-1, s * s, c)
        q, k, v = self.qkv(tokens).view(tokens.shape[0], s * s, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(-1, s * s, c)
        y = self.out(y).view(b, nz, gx, gy, s, s, c).permute(0, 6, 1, 2, 4, 3, 5).reshape(b, c, nz, gx * s, gy * s)
        return y[..., :nx, :ny]


class DualPathBlock(nn.Module):
    """OccFormer's dual-path block: local window attention per slice + global BEV path, gated."""

    def __init__(self, dim: int, heads: int, window: int) -> None:
        super().__init__()
        self.norm = ChannelNorm3d(dim)
        self.local = WindowAttention(dim, heads, window)
        self.bev = nn.ModuleList(nn.Conv2d(dim, dim, 3, padding=d, dilation=d) for d in (1, 2, 4))
        self.gate = nn.Conv3d(dim, 1, 1)
        self.norm2 = ChannelNorm3d(dim)
        self.ffn = nn.Sequential(nn.Conv3d(dim, 2 * dim, 1), nn.GELU(), nn.Conv3d(2 * dim, dim, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm(x)
        local = self.local(h)
        bev = h.mean(dim=2)
        glob = sum(F.gelu(conv(bev)) for conv in self.bev)[:, :, None]
        g = torch.sigmoid(self.gate(h))
        x = x + g * local + (1 - g) * glob
        return x + self.ffn(self.norm2(x))


class OccFormer(ProjectionBaseline):
    def __init__(self, cfg, grid, polar, image_size) -> None:
        super().__init__(cfg, grid, polar, image_size)
        hp: OccFormerParams = cfg.params
        c = cfg.embed_dim
        self.lift = lift_splat_for(self, c)
        self.blocks = nn.Sequential(*(DualPathBlock(c, cfg.num_heads, hp.window) for _ in range(cfg.num_cross_layers)))
        self.head = VoxelHead(c)

    def bev_logits(self, images: torch.Tensor, geometry: CameraGeometry):
        feature = fused_feature_map(image_feature_maps(self.encoder, images))
        volume, _ = self.lift(feature, geometry)
        return self.head(self.blocks(volume)), {}


@register_variant("occformer", "OccFormer")
def _build(cfg, grid, polar, image_size):
    return OccFormer(cfg, grid, polar, image_size)
