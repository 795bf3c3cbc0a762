"""SurroundOcc (Wei et al., ICCV 2023), transferred to one camera and a 2-D BEV output.

Kept: one dense volume of learned voxel queries per scale (``num_scales`` volumes, each half
the previous in x, y and height), each voxel centre projected into the image with K and T and
deformable cross-attention around it into the image level of that scale (coarse volumes read
deep features), 3-D convolutions on every volume, a 3-D deconvolution U-Net that fuses the
scales from coarse to fine, and supervision of every scale with weights 0.5^k against
max-pooled targets. Changed: the occupancy of a scale is the max over z of per-voxel logits
(the targets are 2-D), and its targets are the BEV targets max-pooled to that scale.
Dropped: the averaging over the cameras a voxel hits (one camera) and the semantic classes.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ...geometry import CameraGeometry
from ...hparams import SurroundOccParams
from ...losses import masked_bce
from ..interface import BevOutput
from ..lifting import DeformableSampler
from ..registry import register_variant
from .common import (
    ConvBlock3d,
    ProjectionBaseline,
    VoxelHead,
    bev_shape,
    image_feature_maps,
    pooled_targets,
    sincos_features,
    volume_centres,
)


class VolumeScale(nn.Module):
    """One scale: voxel queries -> cross-attention at the projected centre -> 3-D conv."""

    def __init__(self, dim: int, heads: int, points: int, centres: torch.Tensor) -> None:
        super().__init__()
        self.shape = tuple(centres.shape[:3])  # (Z, X, Y)
        self.register_buffer("centres", centres.reshape(-1, 3), persistent=False)
        self.queries = nn.Parameter(torch.randn(self.centres.shape[0], dim) * 0.02)
        self.register_buffer("position", sincos_features(self.centres, dim, scale=1.0), persistent=False)
        self.cross_attn = DeformableSampler(dim, heads, 1, 1, points, tag="image")
        self.norm = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))
        self.norm2 = nn.LayerNorm(dim)
        self.conv = ConvBlock3d(dim)

    def forward(self, feature: torch.Tensor, uv: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        b = feature.shape[0]
        q = self.queries.unsqueeze(0).expand(b, -1, -1)
        q = self.norm(q + self.cross_attn(q + self.position, uv[:, :, None], valid[:, :, None], [feature]))
        q = self.norm2(q + self.ffn(q))
        return self.conv(q.transpose(1, 2).reshape(b, -1, *self.shape))


class SurroundOcc(ProjectionBaseline):
    def __init__(self, cfg, grid, polar, image_size) -> None:
        super().__init__(cfg, grid, polar, image_size)
        hp: SurroundOccParams = cfg.params
        c, levels = cfg.embed_dim, len(cfg.feature_levels)
        self.strides = [self.stride * 2 ** k for k in range(hp.num_scales)]
        heights = [max(hp.height_bins // 2 ** k, 1) for k in range(hp.num_scales)]
        self.level_of = [min(k, levels - 1) for k in range(hp.num_scales)]  # fine volume, shallow level
        self.scales = nn.ModuleList(
            VolumeScale(c, cfg.num_heads, hp.num_points, volume_centres(grid, s, h, self.z_range))
            for s, h in zip(self.strides, heights, strict=True))
        self.up = nn.ModuleList(
            nn.ConvTranspose3d(c, c, (heights[k] // heights[k + 1], 2, 2), stride=(heights[k] // heights[k + 1], 2, 2))
            for k in range(hp.num_scales - 1))
        self.fuse = nn.ModuleList(ConvBlock3d(c) for _ in range(hp.num_scales - 1))
        self.heads_ = nn.ModuleList(VoxelHead(c) for _ in range(hp.num_scales))
        self.aux_weight = hp.aux_weight

    def reference_points(self) -> torch.Tensor:
        """``(N, 1, 3)``: every scale's voxel centres (the cross-attention's reference points)."""
        return torch.cat([s.centres for s in self.scales])[:, None]

    def bev_logits(self, images: torch.Tensor, geometry: CameraGeometry):
        features = image_feature_maps(self.encoder, images)
        volumes = []
        for k, scale in enumerate(self.scales):
            uv, valid = self.project(scale.centres, geometry)
            volumes.append(scale(features[self.level_of[k]], uv, valid))
        x = volumes[-1]
        outputs = [None] * len(volumes)
        outputs[-1] = self.heads_[-1](x)
        for k in range(len(volumes) - 2, -1, -1):
            up = self.up[k](x)[..., : volumes[k].shape[-2], : volumes[k].shape[-1]]
            up = F.pad(up, (0, volumes[k].shape[-1] - up.shape[-1], 0, volumes[k].shape[-2] - up.shape[-2]))
            x = self.fuse[k](up + volumes[k])
            outputs[k] = self.heads_[k](x)
        return outputs[0], {f"scale_{k}": outputs[k] for k in range(1, len(outputs))}

    def auxiliary_losses(self, output: BevOutput, target: torch.Tensor, weight: torch.Tensor
                         ) -> dict[str, tuple[float, torch.Tensor]]:
        terms = {}
        for k in range(1, len(self.strides)):
            logits = output.aux[f"scale_{k}"]
            t, w = pooled_targets(target, weight, self.strides[k])
            assert t.shape[-2:] == logits.shape[-2:] == bev_shape(self.grid_spec, self.strides[k])
            terms[f"scale_{k}"] = (self.aux_weight * 0.5 ** k, masked_bce(logits, t, w))
        return terms


@register_variant("surroundocc", "SurroundOcc")
def _build(cfg, grid, polar, image_size):
    return SurroundOcc(cfg, grid, polar, image_size)
