"""What the transferred baselines share: the encoder's feature maps, the BEV volume's
reference points, the voxel -> BEV head, the output bias and the multi-scale targets.

Every baseline predicts on a coarse BEV grid (the target grid at ``1 / bev_stride``), upsamples
the logits bilinearly to the target grid and adds a learned per-cell bias at full resolution,
which ``train.init_from_prior`` starts at the training set's occupancy logits exactly as for
the ``tiny`` AquaBEV (``cartesian_cell_bias``): one output-bias initialisation for all rows.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import torch
import torch.nn.functional as F
from torch import nn

from uscenes_tools.config import GridConfig, PolarConfig

from ...config import ModelConfig
from ...geometry import CameraGeometry, project_points
from ...hparams import Volume
from ..decoders import prior_logits
from ..encoder import ImageEncoder
from ..interface import BevModel, BevOutput


def image_feature_maps(encoder: ImageEncoder, images: torch.Tensor) -> list[torch.Tensor]:
    """The encoder's pyramid levels as maps ``[(B, C, h_l, w_l)]``, shallow to deep: the image
    tokens without their image-position encoding (a projection-based method knows where a
    feature lies from the geometry): projection, level embedding, LayerNorm."""
    features = encoder.backbone(encoder.normalise(images))
    maps = []
    for k, f in enumerate(features):
        x = encoder.proj[k](f) + encoder.level_embed[k].to(f.dtype)[:, None, None]
        maps.append(encoder.norm(x.movedim(1, -1)).movedim(-1, 1).contiguous())
    return maps


def fused_feature_map(maps: list[torch.Tensor]) -> torch.Tensor:
    """One map at the finest level's size: the sum of all levels upsampled to it (an FPN-style
    neck, for the lift-splat methods whose depth net reads one map)."""
    size = maps[0].shape[-2:]
    return maps[0] + sum(F.interpolate(m, size=size, mode="bilinear", align_corners=False) for m in maps[1:])


def sincos_features(values: torch.Tensor, dim: int, scale: float) -> torch.Tensor:
    """``(..., D)`` coordinates -> ``(..., dim)`` sinusoidal encoding (dim / D channels each)."""
    per = dim // values.shape[-1]
    k = torch.arange(per // 2, dtype=torch.float32, device=values.device)
    freqs = torch.exp(k * (math.log(100.0) / max(per // 2 - 1, 1))) / scale
    angles = values.float()[..., None] * freqs
    enc = torch.cat([angles.sin(), angles.cos()], dim=-1).flatten(-2)
    return F.pad(enc, (0, dim - enc.shape[-1]))


class ChannelNorm3d(nn.Module):
    """LayerNorm over channels of ``(B, C, Z, X, Y)``; the output is contiguous (as
    ``decoders.ChannelNorm``: a channels-last tensor gives the next convolution's weight a
    gradient of other strides, which DDP copies every step)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(x.movedim(1, -1)).movedim(-1, 1).contiguous()


class ConvBlock3d(nn.Module):
    """Residual ``x + conv(GELU(conv(norm x)))`` with 3 x 3 x 3 kernels (the volumes' 3-D convs)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm = ChannelNorm3d(dim)
        self.conv1 = nn.Conv3d(dim, dim, 3, padding=1)
        self.conv2 = nn.Conv3d(dim, dim, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.gelu(self.conv1(self.norm(x))))


class VoxelHead(nn.Module):
    """``(B, C, Z, X, Y)`` -> BEV logits ``(B, X, Y)``: a per-voxel occupancy logit, then the max
    over z (a column is occupied if anything in it is; height is never supervised)."""

    def __init__(self, dim: int, initial_logit: float = -2.0) -> None:
        super().__init__()
        self.norm = ChannelNorm3d(dim)
        self.hidden = nn.Conv3d(dim, max(dim // 2, 1), 1)
        self.logit = nn.Conv3d(max(dim // 2, 1), 1, 1)
        nn.init.constant_(self.logit.bias, initial_logit)

    def voxel_logits(self, volume: torch.Tensor) -> torch.Tensor:
        return self.logit(F.gelu(self.hidden(self.norm(volume))))[:, 0]

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        return self.voxel_logits(volume).amax(dim=1)

    @torch.no_grad()
    def clear_biases(self) -> None:
        self.logit.bias.zero_()


class BevHead(nn.Module):
    """``(B, C, X, Y)`` -> logits ``(B, X, Y)`` (3 x 3 conv, GELU, 1 x 1: a conv head)."""

    def __init__(self, dim: int, initial_logit: float = -2.0) -> None:
        super().__init__()
        self.norm = nn.GroupNorm(math.gcd(8, dim), dim)
        self.hidden = nn.Conv2d(dim, dim, 3, padding=1)
        self.logit = nn.Conv2d(dim, 1, 1)
        nn.init.constant_(self.logit.bias, initial_logit)

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        return self.logit(F.gelu(self.hidden(self.norm(bev))))[:, 0]

    @torch.no_grad()
    def clear_biases(self) -> None:
        self.logit.bias.zero_()


def bev_shape(grid: GridConfig, stride: int) -> tuple[int, int]:
    nx, ny = grid.shape
    return math.ceil(nx / stride), math.ceil(ny / stride)


def volume_centres(grid: GridConfig, stride: int, height_bins: int, z_range: tuple[float, float]) -> torch.Tensor:
    """``(Z, X', Y', 3)`` centres of the BEV volume's voxels in the reference frame (x, y of the
    coarse cells covering the target grid, z in ``height_bins`` bins of ``z_range``)."""
    nx, ny = bev_shape(grid, stride)
    step = grid.resolution * stride
    x = grid.x_min + (torch.arange(nx, dtype=torch.float64) + 0.5) * step
    y = grid.y_min + (torch.arange(ny, dtype=torch.float64) + 0.5) * step
    dz = (z_range[1] - z_range[0]) / height_bins
    z = z_range[0] + (torch.arange(height_bins, dtype=torch.float64) + 0.5) * dz
    zz, xx, yy = torch.meshgrid(z, x, y, indexing="ij")
    return torch.stack([xx, yy, zz], dim=-1).float()


def pooled_targets(target: torch.Tensor, weight: torch.Tensor, factor: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Targets of a ``factor`` times coarser BEV grid: a coarse cell is observed if any of its
    cells is, occupied if any observed cell is (max pooling, as SurroundOcc's scales)."""
    if factor == 1:
        return target, weight
    w = F.max_pool2d(weight[:, None], factor, factor, ceil_mode=True)[:, 0]
    t = F.max_pool2d((target * weight)[:, None], factor, factor, ceil_mode=True)[:, 0]
    return t, w


def upsample_to_grid(coarse: torch.Tensor, shape: tuple[int, int]) -> torch.Tensor:
    """``(B, X', Y')`` -> ``(B, X, Y)``: bilinear by ``ceil(X / X')``, cropped to the grid."""
    nx, ny = shape
    if coarse.shape[-2:] == (nx, ny):
        return coarse
    f = math.ceil(nx / coarse.shape[-2])
    fine = F.interpolate(coarse[:, None], size=(coarse.shape[-2] * f, coarse.shape[-1] * f), mode="bilinear",
                         align_corners=False)
    return fine[:, 0, :nx, :ny]


class ProjectionBaseline(BevModel, ABC):
    """A transferred method: encoder, a lifting and decoder of its own (``bev_logits``), and
    the shared output stage (upsampling, full-resolution cell bias). ``params`` is the
    method's table (``cfg.params``, an ``aquabev.hparams.Volume`` and more)."""

    uses_geometry = True

    def __init__(self, cfg: ModelConfig, grid: GridConfig, polar: PolarConfig, image_size: tuple[int, int]) -> None:
        super().__init__(grid, polar)
        self.params: Volume = cfg.params
        self.image_size = tuple(image_size)
        self.encoder = ImageEncoder.from_config(cfg, image_size)
        self.stride = self.params.bev_stride
        self.bev_shape = bev_shape(grid, self.stride)
        self.cartesian_bias = nn.Parameter(torch.zeros(grid.shape))
        self.z_range = (self.params.z_min_m, self.params.z_max_m)

    def heads(self) -> list[nn.Module]:
        """The modules whose output bias ``init_from_prior`` clears (the prior moves to the
        full-resolution cell bias)."""
        return [m for m in self.modules() if isinstance(m, VoxelHead | BevHead)]

    def init_from_prior(self, frequency: torch.Tensor) -> None:
        for head in self.heads():
            head.clear_biases()
        with torch.no_grad():
            self.cartesian_bias.copy_(prior_logits(frequency))

    def project(self, points: torch.Tensor, geometry: CameraGeometry) -> tuple[torch.Tensor, torch.Tensor]:
        """Reference-frame points ``(N, 3)`` or ``(B, N, 3)`` -> (normalised uv ``(B, N, 2)``,
        in-view ``(B, N)``) in this model's input image."""
        uv, in_view, _ = project_points(points, geometry, self.image_size)
        return uv, in_view

    def to_cartesian(self, coarse: torch.Tensor) -> torch.Tensor:
        """Coarse BEV logits ``(B, X', Y')`` -> target-grid logits ``(B, X, Y)`` (bilinear
        upsampling by the integer factor that covers the grid, cropped, plus the cell bias)."""
        return upsample_to_grid(coarse, self.grid_spec.shape) + self.cartesian_bias

    def register_voxel_centres(self, height_bins: int) -> torch.Tensor:
        """The reference-frame centres of this model's voxel volume ``(Z, X', Y', 3)``; sets
        ``volume_shape`` and the flat ``(Z * X' * Y', 3)`` buffer ``centres``."""
        centres = volume_centres(self.grid_spec, self.stride, height_bins, self.z_range)
        self.volume_shape = tuple(centres.shape[:3])
        self.register_buffer("centres", centres.reshape(-1, 3), persistent=False)
        return centres

    @abstractmethod
    def bev_logits(self, images: torch.Tensor, geometry: CameraGeometry) -> tuple[torch.Tensor, dict]:
        """Coarse BEV logits ``(B, X', Y')`` and the method's auxiliary outputs."""

    def forward(self, images: torch.Tensor, geometry: CameraGeometry | None = None) -> BevOutput:
        geometry = self.require_geometry(geometry, images)
        coarse, aux = self.bev_logits(images, geometry)
        return BevOutput(logits=self.to_cartesian(coarse), aux=aux)
