"""MonoScene (Cao & de Charette, CVPR 2022), transferred to a 2-D BEV output.

Kept: FLoSP, the features of every voxel centre's projected pixel on every image level, summed
(zeros where the centre is behind the camera or outside the image); a 3-D U-Net on the volume;
the 3-D context relation prior (CRP) at its bottleneck: per relation kind, a learned affinity
between every bottleneck voxel and every supervoxel, supervised by the true relations and used
to aggregate the supervoxels' context; the scene-class affinity loss on the geometry
(precision, recall and specificity of the occupied class over the observed cells).
Changed: the relations are those of binary BEV occupancy (both free, both occupied, different)
between a voxel's BEV cell and a supervoxel's (a column of 2 x 2 bottleneck cells), counted
only where both are observed (unknown ignored); the occupancy is the max over z of per-voxel
logits. Dropped: the frustum proportion loss (it needs per-frustum class distributions of a
3-D ground truth) and the semantic classes.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ...geometry import CameraGeometry
from ...hparams import MonoSceneParams
from ..interface import BevOutput
from ..lifting import sample_bilinear
from ..registry import register_variant
from .common import (
    ConvBlock3d,
    ProjectionBaseline,
    VoxelHead,
    image_feature_maps,
    pooled_targets,
)

RELATIONS = ("free-free", "occupied-occupied", "different")


class ContextRelationPrior(nn.Module):
    """CRP: ``(B, C, Z, X, Y)`` -> same shape plus relation logits ``(B, 3, Z X Y, M)`` to the
    ``M`` supervoxels (columns of 2 x 2 cells)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.query = nn.Conv3d(dim, dim, 1)
        self.key = nn.Linear(dim, dim * len(RELATIONS))
        self.value = nn.Linear(dim, dim)
        self.out = nn.Conv3d(dim * len(RELATIONS), dim, 1)
        self.scale = dim ** -0.5

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, c = x.shape[:2]
        sup = F.avg_pool3d(x, (x.shape[2], 2, 2), ceil_mode=True).flatten(2).transpose(1, 2)  # (B, M, C)
        q = self.query(x).flatten(2).transpose(1, 2)  # (B, V, C)
        keys = self.key(sup).view(b, -1, len(RELATIONS), c).permute(0, 2, 3, 1)  # (B, R, C, M)
        logits = torch.einsum("bvc,brcm->brvm", q, keys) * self.scale
        context = torch.einsum("brvm,bmc->brvc", torch.sigmoid(logits), self.value(sup)) / sup.shape[1]
        context = context.permute(0, 1, 3, 2).reshape(b, -1, *x.shape[2:])
        return x + self.out(context), logits


def relation_targets(target: torch.Tensor, weight: torch.Tensor, heights: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Binary BEV relations between every bottleneck voxel's cell and every supervoxel.

    ``target`` / ``weight`` ``(B, X, Y)`` at the bottleneck's BEV resolution -> one-hot
    relations ``(B, 3, Z X Y, M)`` and their mask ``(B, 1, Z X Y, M)`` (both observed)."""
    t_sup, w_sup = pooled_targets(target, weight, 2)
    occ_v = (target > 0.5).flatten(1).repeat(1, heights)  # voxel order (z, x, y)
    obs_v = (weight > 0).flatten(1).repeat(1, heights)
    occ_m, obs_m = (t_sup > 0.5).flatten(1), (w_sup > 0).flatten(1)
    both_free = ~occ_v[:, :, None] & ~occ_m[:, None, :]
    both_occ = occ_v[:, :, None] & occ_m[:, None, :]
    rel = torch.stack([both_free, both_occ, ~(both_free | both_occ)], dim=1).float()
    return rel, (obs_v[:, :, None] & obs_m[:, None, :]).unsqueeze(1).float()


def scene_class_affinity(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """MonoScene's geometry scene-class affinity loss on the observed cells: ``-log`` of the
    soft precision, recall and specificity of the occupied class (terms with an empty
    denominator are left out), averaged over the batch."""
    p, y, w = torch.sigmoid(logits.float()).flatten(1), target.float().flatten(1), weight.float().flatten(1)
    tp = (w * p * y).sum(1)
    terms = [(tp, (w * p).sum(1)), (tp, (w * y).sum(1)),
             ((w * (1 - p) * (1 - y)).sum(1), (w * (1 - y)).sum(1))]
    loss = logits.new_zeros(logits.shape[0], dtype=torch.float32)
    for num, den in terms:
        loss = loss - torch.where(den > 0, torch.log((num / den.clamp(min=1e-6)).clamp(min=1e-6)), 0.0)
    return loss.mean()


class MonoScene(ProjectionBaseline):
    def __init__(self, cfg, grid, polar, image_size) -> None:
        super().__init__(cfg, grid, polar, image_size)
        hp: MonoSceneParams = cfg.params
        c = cfg.embed_dim
        self.register_voxel_centres(hp.height_bins)
        zf = 2 if hp.height_bins >= 2 else 1
        self.bottleneck_heights = hp.height_bins // zf
        self.enc1 = nn.Sequential(ConvBlock3d(c), ConvBlock3d(c))
        self.down = nn.Conv3d(c, c, (zf, 2, 2), stride=(zf, 2, 2))
        self.enc2 = ConvBlock3d(c)
        self.crp = ContextRelationPrior(c)
        self.up = nn.ConvTranspose3d(c, c, (zf, 2, 2), stride=(zf, 2, 2))
        self.dec1 = ConvBlock3d(c)
        self.head = VoxelHead(c)
        self.aux_weight = hp.aux_weight

    def reference_points(self) -> torch.Tensor:
        """``(N, 1, 3)``: the voxel centres FLoSP reads the image at."""
        return self.centres[:, None]

    def flosp(self, features: list[torch.Tensor], geometry: CameraGeometry) -> torch.Tensor:
        """Features-line-of-sight projection: ``(B, C, Z, X, Y)``, the sum over image levels."""
        uv, valid = self.project(self.centres, geometry)
        grid = uv[:, :, None]  # (B, N, 1, 2)
        volume = sum(sample_bilinear(f, grid)[..., 0] for f in features)  # (B, C, N)
        volume = volume * valid[:, None].to(volume.dtype)
        return volume.view(volume.shape[0], volume.shape[1], *self.volume_shape)

    def bev_logits(self, images: torch.Tensor, geometry: CameraGeometry):
        x1 = self.enc1(self.flosp(image_feature_maps(self.encoder, images), geometry))
        x2 = self.enc2(self.down(F.pad(x1, (0, x1.shape[-1] % 2, 0, x1.shape[-2] % 2))))
        x2, relations = self.crp(x2)
        up = self.up(x2)[..., : x1.shape[-2], : x1.shape[-1]]
        return self.head(self.dec1(up + x1)), {"relations": relations}

    def auxiliary_losses(self, output: BevOutput, target: torch.Tensor, weight: torch.Tensor
                         ) -> dict[str, tuple[float, torch.Tensor]]:
        scal = scene_class_affinity(output.logits, target, weight)
        t, m = pooled_targets(target, weight, 2 * self.stride)
        relations, mask = relation_targets(t, m, self.bottleneck_heights)
        bce = F.binary_cross_entropy_with_logits(output.aux["relations"].float(), relations, reduction="none")
        relation = (bce * mask).sum() / (mask.sum() * len(RELATIONS)).clamp(min=1.0)
        return {"scene_class": (self.aux_weight, scal), "relation": (self.aux_weight, relation)}


@register_variant("monoscene", "MonoScene")
def _build(cfg, grid, polar, image_size):
    return MonoScene(cfg, grid, polar, image_size)
