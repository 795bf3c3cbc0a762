"""TPVFormer (Huang et al., CVPR 2023), transferred to one camera and a 2-D BEV output.

Kept: the tri-perspective view, three planes of learned queries, top (x, y), side (z, x) and
front (z, y); image cross-attention in which each query's reference points lie along the line
perpendicular to its plane (heights for a top query, lateral positions for a side query,
forward positions for a front query), projected into the image with K and T and read by
deformable attention (points behind the camera or outside the image contribute nothing);
cross-view hybrid attention, in which a query reads, deformably, its own plane around itself
and the other two planes along the line through it; ``num_cross_layers`` layers of both, then
hybrid-only layers (3 + 2 in the original); a voxel's feature is the sum of its three
projections' features, decoded per voxel. Changed: the per-voxel decoder's output is a binary
occupancy logit, collapsed to BEV by the max over z. Dropped: the multi-camera hits averaging
and the semantic classes (and the point-level supervision of the LiDAR segmentation task).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ...geometry import CameraGeometry
from ...hparams import TPVFormerParams
from ..lifting import DeformableSampler
from ..registry import register_variant
from .common import (
    ProjectionBaseline,
    VoxelHead,
    image_feature_maps,
    sincos_features,
    volume_centres,
)

PLANES = ("top", "side", "front")  # (X, Y), (Z, X), (Z, Y)
LINE_ANCHORS = 4  # reference points per other plane in the hybrid attention


def _norm(index: torch.Tensor, n: int) -> torch.Tensor:
    return (index.float() + 0.5) / n * 2 - 1


def _spaced(n: int, k: int) -> torch.Tensor:
    """``k`` indices spread evenly over ``range(n)``."""
    return torch.linspace(0, n - 1, min(k, n)).round().long()


def plane_geometry(centres: torch.Tensor, line_points: int) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Per plane: the 3-D reference points of its queries' perpendicular lines ``(N, A, 3)`` and
    the queries' own 3-D positions on the plane for their encoding ``(N, 3)``.

    ``centres`` ``(Z, X, Y, 3)`` voxel centres. Top queries (x, y) take every height; side
    queries (z, x) ``line_points`` lateral positions; front queries (z, y) ``line_points``
    forward positions."""
    nz, nx, ny, _ = centres.shape
    top = centres.permute(1, 2, 0, 3).reshape(nx * ny, nz, 3)
    side = centres[:, :, _spaced(ny, line_points)].reshape(nz * nx, -1, 3)
    front = centres[:, _spaced(nx, line_points)].permute(0, 2, 1, 3).reshape(nz * ny, -1, 3)
    return {"top": (top, top.mean(1)), "side": (side, centres.mean(2).reshape(-1, 3)),
            "front": (front, centres.mean(1).reshape(-1, 3))}


def hybrid_references(nz: int, nx: int, ny: int, anchors: int) -> dict[str, torch.Tensor]:
    """Per plane: normalised references ``(N, 3 planes, A, 2)`` of its queries on the three
    plane maps (top map rows x / cols y, side rows z / cols x, front rows z / cols y): the
    query itself on its own plane, the line through it on the other two."""
    z, x, y = (torch.arange(n) for n in (nz, nx, ny))
    zs, xs, ys = _spaced(nz, anchors), _spaced(nx, anchors), _spaced(ny, anchors)

    def pack(col: torch.Tensor, row: torch.Tensor, ncol: int, nrow: int) -> torch.Tensor:
        return torch.stack([_norm(col, ncol), _norm(row, nrow)], -1)

    def line(values: torch.Tensor) -> torch.Tensor:  # repeat or pad a line to ``anchors`` points
        return values[torch.arange(anchors) % len(values)]

    gx, gy = torch.meshgrid(x, y, indexing="ij")  # top queries
    top = torch.stack([
        pack(gy[..., None].expand(-1, -1, anchors), gx[..., None].expand(-1, -1, anchors), ny, nx),
        pack(gx[..., None].expand(-1, -1, anchors), line(zs).expand(nx, ny, -1), nx, nz),
        pack(gy[..., None].expand(-1, -1, anchors), line(zs).expand(nx, ny, -1), ny, nz)], 2).reshape(nx * ny, 3, anchors, 2)
    sz, sx = torch.meshgrid(z, x, indexing="ij")  # side queries
    side = torch.stack([
        pack(line(ys).expand(nz, nx, -1), sx[..., None].expand(-1, -1, anchors), ny, nx),
        pack(sx[..., None].expand(-1, -1, anchors), sz[..., None].expand(-1, -1, anchors), nx, nz),
        pack(line(ys).expand(nz, nx, -1), sz[..., None].expand(-1, -1, anchors), ny, nz)], 2).reshape(nz * nx, 3, anchors, 2)
    fz, fy = torch.meshgrid(z, y, indexing="ij")  # front queries
    front = torch.stack([
        pack(fy[..., None].expand(-1, -1, anchors), line(xs).expand(nz, ny, -1), ny, nx),
        pack(line(xs).expand(nz, ny, -1), fz[..., None].expand(-1, -1, anchors), nx, nz),
        pack(fy[..., None].expand(-1, -1, anchors), fz[..., None].expand(-1, -1, anchors), ny, nz)], 2).reshape(nz * ny, 3, anchors, 2)
    return {"top": top, "side": side, "front": front}


class TPVLayer(nn.Module):
    """Optional image cross-attention, then cross-view hybrid attention, then FFN, per plane."""

    def __init__(self, dim: int, heads: int, levels: int, anchors: dict[str, int], points: int,
                 mlp_ratio: float, cross: bool) -> None:
        super().__init__()
        self.cross = nn.ModuleDict({p: DeformableSampler(dim, heads, levels, anchors[p], points) for p in PLANES}) \
            if cross else None
        self.hybrid = nn.ModuleDict({p: DeformableSampler(dim, heads, 3, LINE_ANCHORS, points, tag="tpv")
                                     for p in PLANES})
        hidden = int(dim * mlp_ratio)
        self.ffn = nn.ModuleDict({p: nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))
                                  for p in PLANES})
        self.norms = nn.ModuleDict({p: nn.ModuleList(nn.LayerNorm(dim) for _ in range(3 if cross else 2))
                                    for p in PLANES})

    def forward(self, q: dict, pos: dict, shapes: dict, image: dict, hybrid_ref: dict, features: list) -> dict:
        b, c = q["top"].shape[0], q["top"].shape[-1]
        if self.cross is not None:
            q = {p: self.norms[p][2](q[p] + self.cross[p](q[p] + pos[p], *image[p], features)) for p in PLANES}
        maps = [q[p].transpose(1, 2).reshape(b, c, *shapes[p]) for p in PLANES]
        q = {p: self.norms[p][0](q[p] + self.hybrid[p](q[p] + pos[p], hybrid_ref[p].expand(b, -1, -1, -1, -1),
                                                       None, maps)) for p in PLANES}
        return {p: self.norms[p][1](q[p] + self.ffn[p](q[p])) for p in PLANES}


class TPVFormer(ProjectionBaseline):
    def __init__(self, cfg, grid, polar, image_size) -> None:
        super().__init__(cfg, grid, polar, image_size)
        hp: TPVFormerParams = cfg.params
        c, (nx, ny), nz = cfg.embed_dim, self.bev_shape, hp.height_bins
        centres = volume_centres(grid, self.stride, nz, self.z_range)
        self.shapes = {"top": (nx, ny), "side": (nz, nx), "front": (nz, ny)}
        self.dims = (nz, nx, ny)
        lines = plane_geometry(centres, max(nz, LINE_ANCHORS))
        for p in PLANES:
            self.register_buffer(f"lines_{p}", lines[p][0], persistent=False)
            self.register_buffer(f"pos_{p}", sincos_features(lines[p][1], c, scale=1.0), persistent=False)
            self.register_buffer(f"hybrid_{p}", hybrid_references(nz, nx, ny, LINE_ANCHORS)[p][None],
                                 persistent=False)
            setattr(self, f"queries_{p}", nn.Parameter(torch.randn(math.prod(self.shapes[p]), c) * 0.02))
        anchors = {p: lines[p][0].shape[1] for p in PLANES}
        levels = len(cfg.feature_levels)
        hybrid_only = max(1, math.ceil(2 * cfg.num_cross_layers / 3))
        self.layers = nn.ModuleList(
            TPVLayer(c, cfg.num_heads, levels, anchors, hp.num_points, cfg.mlp_ratio, cross=k < cfg.num_cross_layers)
            for k in range(cfg.num_cross_layers + hybrid_only))
        self.head = VoxelHead(c)

    def reference_points(self) -> torch.Tensor:
        """Every plane's perpendicular-line points, ``(N, A, 3)`` per plane concatenated over N
        (planes with different A are padded by repeating their last point)."""
        lines = [getattr(self, f"lines_{p}") for p in PLANES]
        a = max(line.shape[1] for line in lines)
        return torch.cat([torch.cat([line, line[:, -1:].expand(-1, a - line.shape[1], -1)], 1) for line in lines])

    def bev_logits(self, images: torch.Tensor, geometry: CameraGeometry):
        features = image_feature_maps(self.encoder, images)
        b = images.shape[0]
        image, q, pos, hybrid = {}, {}, {}, {}
        for p in PLANES:
            lines = getattr(self, f"lines_{p}")
            uv, valid = self.project(lines.reshape(-1, 3), geometry)
            image[p] = (uv.view(b, *lines.shape[:2], 2), valid.view(b, *lines.shape[:2]))
            q[p] = getattr(self, f"queries_{p}").unsqueeze(0).expand(b, -1, -1)
            pos[p], hybrid[p] = getattr(self, f"pos_{p}"), getattr(self, f"hybrid_{p}")
        for layer in self.layers:
            q = layer(q, pos, self.shapes, image, hybrid, features)
        nz, nx, ny = self.dims
        c = q["top"].shape[-1]
        top = q["top"].transpose(1, 2).reshape(b, c, 1, nx, ny)
        side = q["side"].transpose(1, 2).reshape(b, c, nz, nx, 1)
        front = q["front"].transpose(1, 2).reshape(b, c, nz, 1, ny)
        return self.head(top + side + front), {}


@register_variant("tpvformer", "TPVFormer")
def _build(cfg, grid, polar, image_size):
    return TPVFormer(cfg, grid, polar, image_size)
