"""BEVFormer (Li et al., ECCV 2022), transferred to one camera and a 2-D BEV output.

Kept: a grid of learned BEV queries with a positional encoding of their (x, y); per layer a
BEV self-attention that is deformable (around the query's own position), spatial
cross-attention that lifts a pillar of ``height_bins`` anchors at every query's (x, y) into
the image with K and T and reads multi-scale features around each projected anchor
(anchors behind the camera or outside the image contribute nothing), and an FFN, each with
a residual and post-norm as in the original; a convolutional head on the final BEV.
Dropped: temporal self-attention over the previous BEV and the CAN bus (one frame, no ego
motion), the averaging over the cameras a query hits (one camera). Changed: the temporal
self-attention becomes deformable self-attention over the current BEV only, as BEVFormer's
own single-frame ablation does.
"""

from __future__ import annotations

import torch
from torch import nn

from ...geometry import CameraGeometry
from ...hparams import BEVFormerParams
from ..lifting import DeformableSampler
from ..registry import register_variant
from .common import BevHead, ProjectionBaseline, image_feature_maps, sincos_features, volume_centres


class BEVFormerLayer(nn.Module):
    """Deformable BEV self-attention -> spatial cross-attention -> FFN (post-norm)."""

    def __init__(self, dim: int, heads: int, levels: int, anchors: int, points: int, mlp_ratio: float) -> None:
        super().__init__()
        self.self_attn = DeformableSampler(dim, heads, 1, 1, points, tag="bev")
        self.cross_attn = DeformableSampler(dim, heads, levels, anchors, points, tag="image")
        self.ffn = nn.Sequential(nn.Linear(dim, int(dim * mlp_ratio)), nn.GELU(), nn.Linear(int(dim * mlp_ratio), dim))
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(3))

    def forward(self, q: torch.Tensor, pos: torch.Tensor, bev_ref: torch.Tensor, shape: tuple[int, int],
                image_ref: torch.Tensor, valid: torch.Tensor, features: list[torch.Tensor]) -> torch.Tensor:
        b, _, c = q.shape
        bev_map = q.transpose(1, 2).reshape(b, c, *shape)
        q = self.norms[0](q + self.self_attn(q + pos, bev_ref, None, [bev_map]))
        q = self.norms[1](q + self.cross_attn(q + pos, image_ref, valid, features))
        return self.norms[2](q + self.ffn(q))


class BEVFormer(ProjectionBaseline):
    def __init__(self, cfg, grid, polar, image_size) -> None:
        super().__init__(cfg, grid, polar, image_size)
        hp: BEVFormerParams = cfg.params
        nx, ny = self.bev_shape
        c = cfg.embed_dim
        self.queries = nn.Parameter(torch.randn(nx * ny, c) * 0.02)
        centres = volume_centres(grid, self.stride, hp.height_bins, self.z_range)  # (Z, X', Y', 3)
        self.register_buffer("anchors", centres.permute(1, 2, 0, 3).reshape(nx * ny, hp.height_bins, 3),
                             persistent=False)
        xy = centres[0, ..., :2].reshape(-1, 2)
        self.register_buffer("position", sincos_features(xy, c, scale=1.0), persistent=False)
        # The self-attention's reference: each query's own cell in the BEV map (normalised).
        rows = (torch.arange(nx) + 0.5) / nx * 2 - 1
        cols = (torch.arange(ny) + 0.5) / ny * 2 - 1
        rr, cc = torch.meshgrid(rows, cols, indexing="ij")
        self.register_buffer("bev_ref", torch.stack([cc, rr], -1).view(1, nx * ny, 1, 2), persistent=False)
        levels = len(cfg.feature_levels)
        self.layers = nn.ModuleList(BEVFormerLayer(c, cfg.num_heads, levels, hp.height_bins, hp.num_points,
                                                   cfg.mlp_ratio) for _ in range(cfg.num_cross_layers))
        self.head = BevHead(c)

    def reference_points(self) -> torch.Tensor:
        """``(N, Z, 3)``: the pillar anchors whose projections the cross-attention reads around."""
        return self.anchors

    def bev_logits(self, images: torch.Tensor, geometry: CameraGeometry):
        features = image_feature_maps(self.encoder, images)
        b, (nx, ny) = images.shape[0], self.bev_shape
        n, z = self.anchors.shape[:2]
        uv, valid = self.project(self.anchors.reshape(-1, 3), geometry)
        image_ref, valid = uv.view(b, n, z, 2), valid.view(b, n, z)
        q = self.queries.unsqueeze(0).expand(b, -1, -1)
        bev_ref = self.bev_ref.expand(b, -1, -1, -1)
        for layer in self.layers:
            q = layer(q, self.position, bev_ref, (nx, ny), image_ref, valid, features)
        bev = q.transpose(1, 2).reshape(b, -1, nx, ny)
        return self.head(bev), {}


@register_variant("bevformer", "BEVFormer")
def _build(cfg, grid, polar, image_size):
    return BEVFormer(cfg, grid, polar, image_size)
