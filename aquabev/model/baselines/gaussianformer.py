"""GaussianFormer† (Huang et al., ECCV 2024), the calibration-free reading of Table 1.

Kept: the scene as a set of learnable 3-D semantic Gaussians (mean, scale, rotation as a
quaternion, opacity, feature); ``num_cross_layers`` refinement blocks, each self-encoding among
the Gaussians, image cross-attention, an FFN and a refinement of every Gaussian's properties
from its updated feature (residual updates of mean, scale, rotation and opacity); the
Gaussian-to-voxel splatting, local (every Gaussian only touches the cells within
``splat_radius`` of its mean, by ``scatter_add``, not a dense Gaussians x cells product).
Changed (the dagger): the image cross-attention uses no camera: each Gaussian's query attends
to the image tokens (with their fixed image-position encoding), where the original projects
keypoints around each mean with K and T and samples there. The paper's Geometry column calls
the method "calibration free", and defines that for AquaBEV as moving image features to BEV
without the camera-to-sonar extrinsics; learned attention in place of the projection is the
reading closest to that (docs/aquabev.md). The splat is the xy marginal of each Gaussian
(the 2 x 2 block of its covariance) onto the BEV grid, at the target resolution; the
occupancy logit of a cell is a learned background logit plus the opacity-weighted sum of the
Gaussians' occupancy logits. Dropped: the sparse-convolution self-encoding (replaced by
self-attention among the Gaussians, the same role on a few hundred of them), the semantic
classes, 3-D supervision.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from uscenes_tools.config import GridConfig, PolarConfig

from ...config import ModelConfig
from ...geometry import CameraGeometry
from ...hparams import GaussianFormerParams
from ..decoders import prior_logits
from ..encoder import ImageEncoder
from ..interface import BevModel, BevOutput
from ..registry import register_variant
from .common import sincos_features

INITIAL_SCALE_M = 0.25  # a Gaussian starts covering a few 0.1 m cells
MIN_SCALE_M = 0.05
WINDOW_SIGMAS = 2.5  # the splat window holds +-2.5 sigma: scales are bounded to fit it


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """``(..., 4)`` (w, x, y, z), normalised here -> ``(..., 3, 3)``."""
    w, x, y, z = F.normalize(q, dim=-1).unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).view(*q.shape[:-1], 3, 3)


class RefinementBlock(nn.Module):
    """Self-encoding among Gaussians, image cross-attention (no camera), FFN, property update."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        hidden = int(dim * mlp_ratio)
        self.ffn = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(3))
        self.refine = nn.Linear(dim, 3 + 3 + 4 + 1 + 1)  # mean, scale (logit), rotation, opacity, logit
        nn.init.zeros_(self.refine.weight)
        nn.init.zeros_(self.refine.bias)

    def forward(self, q: torch.Tensor, pos: torch.Tensor, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.norms[0](q + pos)
        q = q + self.self_attn(h, h, h, need_weights=False)[0]
        q = q + self.cross_attn(self.norms[1](q + pos), tokens, tokens, need_weights=False)[0]
        q = q + self.ffn(self.norms[2](q))
        return q, self.refine(q)


class GaussianFormer(BevModel):
    uses_geometry = False

    def __init__(self, cfg: ModelConfig, grid: GridConfig, polar: PolarConfig, image_size: tuple[int, int]) -> None:
        super().__init__(grid, polar)
        hp: GaussianFormerParams = cfg.params
        c, n = cfg.embed_dim, hp.num_gaussians
        self.encoder = ImageEncoder.from_config(cfg, image_size)
        self.register_buffer("low", torch.tensor([grid.x_min, grid.y_min, hp.z_min_m]), persistent=False)
        self.register_buffer("high", torch.tensor([grid.x_max, grid.y_max, hp.z_max_m]), persistent=False)
        g = torch.Generator().manual_seed(0)
        self.mean_logit = nn.Parameter(torch.logit(torch.rand(n, 3, generator=g) * 0.96 + 0.02))
        self.max_scale = max(hp.splat_radius * grid.resolution / WINDOW_SIGMAS, 2 * MIN_SCALE_M)
        # Scales live in (MIN_SCALE_M, max_scale) through a sigmoid: a hard clamp would stop the
        # gradient of every Gaussian that reached a bound, and at the upper one it kept them there.
        start = min(INITIAL_SCALE_M, (MIN_SCALE_M + self.max_scale) / 2)
        self.scale_logit = nn.Parameter(torch.full((n, 3), math.log((start - MIN_SCALE_M) / (self.max_scale - start))))
        self.rotation = nn.Parameter(torch.tensor([1.0, 0.0, 0.0, 0.0]).repeat(n, 1))
        self.opacity_logit = nn.Parameter(torch.zeros(n))
        self.features = nn.Parameter(torch.randn(n, c) * 0.02)
        # Small random occupancy logits: with all zero no gradient would reach the means and
        # scales before the logits had moved (a splat of zeros does not depend on them).
        self.logit_init = nn.Parameter(torch.randn(n, generator=g) * 0.1)
        self.pos_mlp = nn.Sequential(nn.Linear(c, c), nn.GELU(), nn.Linear(c, c))
        self.blocks = nn.ModuleList(RefinementBlock(c, cfg.num_heads, cfg.mlp_ratio) for _ in range(cfg.num_cross_layers))
        self.background = nn.Parameter(torch.tensor(-2.0))
        self.cartesian_bias = nn.Parameter(torch.zeros(grid.shape))
        self.radius = hp.splat_radius
        self.dim = c

    def init_from_prior(self, frequency: torch.Tensor) -> None:
        with torch.no_grad():
            self.background.zero_()
            self.cartesian_bias.copy_(prior_logits(frequency))

    def gaussians(self, tokens: torch.Tensor) -> dict[str, torch.Tensor]:
        """Refined Gaussians of a batch: means ``(B, N, 3)`` (m), scales ``(B, N, 3)`` (m),
        rotations ``(B, N, 3, 3)``, opacities ``(B, N)``, occupancy logits ``(B, N)``."""
        b = tokens.shape[0]
        expand = lambda p: p.unsqueeze(0).expand(b, *p.shape)  # noqa: E731
        mean, scale_logit, rot, opacity = (expand(p) for p in (self.mean_logit, self.scale_logit, self.rotation,
                                                             self.opacity_logit))
        q, logit = expand(self.features), expand(self.logit_init)
        for block in self.blocks:
            box = self.low + (self.high - self.low) * torch.sigmoid(mean)
            pos = self.pos_mlp(sincos_features(box, self.dim, scale=1.0))
            q, delta = block(q, pos, tokens)
            mean = mean + delta[..., 0:3]
            scale_logit = scale_logit + delta[..., 3:6]
            rot = rot + delta[..., 6:10]
            opacity = opacity + delta[..., 10]
            logit = logit + delta[..., 11]
        scale = MIN_SCALE_M + (self.max_scale - MIN_SCALE_M) * torch.sigmoid(scale_logit)
        return {"mean": self.low + (self.high - self.low) * torch.sigmoid(mean), "scale": scale,
                "rotation": quaternion_to_matrix(rot), "opacity": torch.sigmoid(opacity), "logit": logit}

    def splat(self, gs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Local splatting of the Gaussians' xy marginals onto the BEV grid: ``(B, X, Y)``."""
        grid, r = self.grid_spec, self.radius
        nx, ny = grid.shape
        cov = gs["rotation"] @ torch.diag_embed(gs["scale"] ** 2) @ gs["rotation"].transpose(-1, -2)
        cov = cov[..., :2, :2] + torch.eye(2, device=cov.device) * (0.5 * grid.resolution) ** 2
        inv = _inverse_2x2(cov)  # (B, N, 2, 2)
        centre = torch.floor((gs["mean"][..., :2] - self.low[:2]) / grid.resolution).long()  # (B, N, 2)
        offsets = torch.arange(-r, r + 1, device=centre.device)
        di, dj = torch.meshgrid(offsets, offsets, indexing="ij")
        cells = centre[:, :, None] + torch.stack([di.flatten(), dj.flatten()], -1)  # (B, N, W, 2)
        xy = self.low[:2] + (cells.float() + 0.5) * grid.resolution
        d = xy - gs["mean"][:, :, None, :2]
        mahal = torch.einsum("bnwi,bnij,bnwj->bnw", d, inv, d)
        value = gs["opacity"][..., None] * torch.exp(-0.5 * mahal) * gs["logit"][..., None]
        inside = (cells[..., 0] >= 0) & (cells[..., 0] < nx) & (cells[..., 1] >= 0) & (cells[..., 1] < ny)
        flat = (cells[..., 0] * ny + cells[..., 1]).clamp(0, nx * ny - 1)
        value = torch.where(inside, value, torch.zeros_like(value))
        out = value.new_zeros(value.shape[0], nx * ny).scatter_add_(1, flat.flatten(1), value.flatten(1))
        return out.view(-1, nx, ny)

    def forward(self, images: torch.Tensor, geometry: CameraGeometry | None = None) -> BevOutput:
        gs = self.gaussians(self.encoder(images))
        return BevOutput(logits=self.background + self.splat(gs) + self.cartesian_bias, aux={"mean": gs["mean"]})


@register_variant("gaussianformer", "GaussianFormer†")
def _build(cfg, grid, polar, image_size):
    return GaussianFormer(cfg, grid, polar, image_size)


def _inverse_2x2(m: torch.Tensor) -> torch.Tensor:
    """``(..., 2, 2)`` inverse in closed form (the covariances are positive definite): an
    exported ONNX graph has no general matrix inverse."""
    a, b, c, d = m[..., 0, 0], m[..., 0, 1], m[..., 1, 0], m[..., 1, 1]
    det = a * d - b * c
    return torch.stack([torch.stack([d, -b], -1), torch.stack([-c, a], -1)], -2) / det[..., None, None]
