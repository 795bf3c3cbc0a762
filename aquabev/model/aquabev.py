"""The assembled models and the variant registry.

Every variant is a ``BevModel``: ``forward(images, geometry)`` maps RGB ``(B, 3, H, W)``
float in [0, 255] and the batch's ``CameraGeometry`` (intrinsics at the input size and the
camera pose in the BEV frame, ``aquabev.geometry``) to a ``BevOutput`` with Cartesian logits
``(B, X, Y)``; calibration-free variants ignore the geometry, projection-based ones
(``uses_geometry``) require it; ``loss(output, target,
weight)`` returns the training objective; ``valid`` ``(X, Y)`` bool marks the cells inside the
polar sector (the only cells that enter loss and metrics). Training, evaluation and the
benchmark only use this interface, so a new method (one of the seven transferred baselines
of Table 1, say) is one class plus one ``@register_variant`` builder.

Registered: ``aquabev`` (polar queries + causal range decoder), ``polar`` (polar queries +
conventional 2-D decoder), ``cartesian`` (Cartesian queries + 2-D decoder, no warp),
``polar_survival``, ``polar_metric_angular``, ``polar_full_context`` (AquaBEV's causal
decoder plus survival supervision, metric angular coupling, or full range context) and
``prior`` (per-cell training-set occupancy frequency).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from uscenes_tools.config import GridConfig, PolarConfig
from uscenes_tools.errors import ConfigError

from ..config import ModelConfig
from ..geometry import CameraGeometry
from ..losses import masked_bce, survival_loss
from .decoders import OccupancyHead, RangeDecoder, SpatialDecoder, prior_logits
from .encoder import ImageEncoder
from .polar import (
    AzimuthAttentionPrior,
    QueryField,
    cartesian_positions,
    polar_bin_centres,
    polar_positions,
    polar_query_init,
)
from .warp import PolarToCartesian, cartesian_to_polar, sector_mask


@dataclass
class BevOutput:
    logits: torch.Tensor  # (B, X, Y) Cartesian logits
    polar_logits: torch.Tensor | None = None  # (B, A, R) for polar variants
    aux: dict[str, torch.Tensor] | None = None  # a method's intermediate outputs for its own losses


class BevModel(nn.Module):
    """Interface of every variant. Subclasses set ``valid`` and implement ``forward``."""

    trainable = True
    uses_geometry = False  # projection-based variants: forward needs the batch geometry

    def __init__(self, grid: GridConfig, polar: PolarConfig) -> None:
        super().__init__()
        self.grid_spec, self.polar_spec = grid, polar
        self.register_buffer("valid", sector_mask(grid, polar), persistent=False)

    def loss(self, output: BevOutput, target: torch.Tensor, weight: torch.Tensor) -> dict[str, torch.Tensor]:
        """``target`` ``(B, X, Y)`` occupancy in [0, 1], ``weight`` ``(B, X, Y)`` observation
        weight (the mask M, soft under MixUp) -> ``{"loss": total, ...parts}``."""
        occ = masked_bce(output.logits, target, weight * self.valid)
        return {"loss": occ, "occ": occ.detach()}

    def init_from_prior(self, frequency: torch.Tensor) -> None:
        """Start the per-cell output bias at the training set's occupancy frequency ``(X, Y)``
        (``train.init_from_prior``); variants without one ignore it."""

    def require_geometry(self, geometry: CameraGeometry | None, images: torch.Tensor) -> CameraGeometry:
        """The geometry of a projection-based variant's batch, checked."""
        if geometry is None:
            raise ConfigError(f"{type(self).__name__} projects BEV cells into the image and needs the camera "
                              "geometry (K and T_ref_camera) of every frame")
        # Shapes, not len(): int() would fix the batch size in an exported graph.
        if geometry.K.shape[0] != images.shape[0]:
            raise ValueError(f"geometry of {geometry.K.shape[0]} frames for a batch of {images.shape[0]}")
        return geometry


class PolarBEVModel(BevModel):
    """Encoder -> polar query field (A x R) -> decoder -> head -> polar logits -> warp."""

    def __init__(self, cfg: ModelConfig, grid: GridConfig, polar: PolarConfig,
                 image_size: tuple[int, int], decoder: nn.Module, survival_weight: float = 0.0) -> None:
        super().__init__(grid, polar)
        self.encoder = ImageEncoder(cfg.timm_name, cfg.embed_dim, cfg.feature_levels, image_size, cfg.pretrained,
                                    cfg.input_norm)
        self.field = QueryField(polar.num_azimuth, polar.num_range, polar_positions(polar, cfg.embed_dim),
                                cfg.num_heads, cfg.num_cross_layers, cfg.mlp_ratio,
                                query_init=polar_query_init(polar, cfg.embed_dim))
        self.attention_prior = AzimuthAttentionPrior(polar, cfg.num_heads) if cfg.azimuth_attention_prior else None
        self.decoder = decoder
        self.head = OccupancyHead(cfg.embed_dim, (polar.num_azimuth, polar.num_range))
        self.warp = PolarToCartesian(grid, polar)
        self.survival_weight = survival_weight
        self.cartesian_bias = nn.Parameter(torch.zeros(grid.shape)) if cfg.cartesian_cell_bias else None

    def init_from_prior(self, frequency: torch.Tensor) -> None:
        if self.cartesian_bias is None:
            self.head.set_cell_prior(cartesian_to_polar(frequency, self.grid_spec, self.polar_spec))
            return
        # The prior lives at full Cartesian resolution; the polar head's biases start at zero
        # and its image-dependent part at its random init (see ``OccupancyHead.set_cell_prior``).
        self.head.clear_biases()
        with torch.no_grad():
            self.cartesian_bias.copy_(prior_logits(frequency))

    def forward(self, images: torch.Tensor, geometry: CameraGeometry | None = None) -> BevOutput:
        tokens, columns = self.encoder.tokens_and_columns(images)
        prior = None if self.attention_prior is None else self.attention_prior(columns)
        polar_logits = self.head(self.decoder(self.field(tokens, prior)))
        logits = self.warp(polar_logits)
        if self.cartesian_bias is not None:
            logits = logits + self.cartesian_bias
        return BevOutput(logits=logits, polar_logits=polar_logits)

    def loss(self, output: BevOutput, target: torch.Tensor, weight: torch.Tensor) -> dict[str, torch.Tensor]:
        parts = super().loss(output, target, weight)
        if self.survival_weight > 0:
            surv = survival_loss(output.polar_logits, self.warp, weight * self.valid)
            parts["loss"] = parts["loss"] + self.survival_weight * surv
            parts["survival"] = surv.detach()
        return parts


class CartesianBEVModel(BevModel):
    """Encoder -> Cartesian query field (X/s x Y/s) -> 2-D decoder -> head -> upsampled logits."""

    def __init__(self, cfg: ModelConfig, grid: GridConfig, polar: PolarConfig, image_size: tuple[int, int]) -> None:
        super().__init__(grid, polar)
        rows, cols, position = cartesian_positions(grid, cfg.cartesian_stride, cfg.embed_dim)
        self.encoder = ImageEncoder(cfg.timm_name, cfg.embed_dim, cfg.feature_levels, image_size, cfg.pretrained,
                                    cfg.input_norm)
        self.field = QueryField(rows, cols, position, cfg.num_heads, cfg.num_cross_layers, cfg.mlp_ratio)
        self.decoder = SpatialDecoder(cfg.embed_dim, cfg.dilations, cfg.decoder_kernel)
        self.head = OccupancyHead(cfg.embed_dim, (rows, cols))
        self.stride = cfg.cartesian_stride

    def init_from_prior(self, frequency: torch.Tensor) -> None:
        s = self.stride
        coarse = F.avg_pool2d(frequency.float()[None, None], s, s, ceil_mode=True, count_include_pad=False)
        self.head.set_cell_prior(coarse[0, 0])

    def forward(self, images: torch.Tensor, geometry: CameraGeometry | None = None) -> BevOutput:
        coarse = self.head(self.decoder(self.field(self.encoder(images))))
        if self.stride == 1:
            return BevOutput(logits=coarse)
        fine = F.interpolate(coarse.unsqueeze(1), scale_factor=self.stride, mode="bilinear", align_corners=False)
        nx, ny = self.grid_spec.shape
        return BevOutput(logits=fine[:, 0, :nx, :ny])


class PriorModel(BevModel):
    """Sanity baseline: per-cell occupancy frequency over the training targets' observed cells.

    Ignores the image. ``fit`` stores ``logit(freq) - logit(threshold)`` so that the common 0.5
    probability threshold of evaluation predicts "occupied" exactly where ``freq > threshold``.
    """

    trainable = False

    def __init__(self, grid: GridConfig, polar: PolarConfig) -> None:
        super().__init__(grid, polar)
        self.register_buffer("frequency", torch.zeros(grid.shape))
        self.register_buffer("threshold", torch.tensor(0.5))

    def fit(self, counts: PriorCounts, threshold: float, choose_threshold: bool) -> None:
        freq = counts.frequency()
        if choose_threshold:
            threshold = best_prior_threshold(freq, counts.visible_occupied, counts.visible)
        self.frequency.copy_(torch.from_numpy(freq).float())
        self.threshold.fill_(float(threshold))

    def forward(self, images: torch.Tensor, geometry: CameraGeometry | None = None) -> BevOutput:
        eps = 1e-4
        p = self.frequency.clamp(eps, 1 - eps)
        t = self.threshold.clamp(eps, 1 - eps)
        logits = torch.logit(p) - torch.logit(t)
        return BevOutput(logits=logits.unsqueeze(0).expand(images.shape[0], -1, -1))


@dataclass(frozen=True)
class PriorCounts:
    """Per-cell counts over the training targets, each ``(X, Y)`` int64."""

    occupied: np.ndarray  # frames with the cell occupied
    observed: np.ndarray  # frames with the cell observed (occupied or free)
    visible_occupied: np.ndarray  # frames with the cell occupied and camera-visible
    visible: np.ndarray  # frames with the cell camera-visible

    def frequency(self) -> np.ndarray:
        """``(X, Y)`` float64 occupied / observed per cell (0 where never observed)."""
        return self.occupied / np.maximum(self.observed, 1)


def best_prior_threshold(freq: np.ndarray, visible_occupied: np.ndarray, visible: np.ndarray) -> float:
    """The threshold on ``freq`` that maximises dataset-summed Visible IoU on the counts.

    A constant map predicts the same cells in every frame, so TP/FP/FN follow from the counts.
    """
    best, best_iou = 0.5, -1.0
    total_occupied = visible_occupied.sum()
    for t in np.unique(np.round(freq[visible > 0], 3)):
        predicted = freq > t - 1e-9
        tp = visible_occupied[predicted].sum()
        fp = (visible - visible_occupied)[predicted].sum()
        iou = tp / max(tp + fp + (total_occupied - tp), 1)
        if iou > best_iou:
            best, best_iou = float(t) - 1e-6, iou
    return min(max(best, 1e-3), 1 - 1e-3)


# ---------------------------------------------------------------------------- registry

Builder = Callable[[ModelConfig, GridConfig, PolarConfig, tuple[int, int]], BevModel]


@dataclass(frozen=True)
class Variant:
    name: str
    label: str  # row label of the result tables
    build: Builder


VARIANTS: dict[str, Variant] = {}


def register_variant(name: str, label: str) -> Callable[[Builder], Builder]:
    """Decorator: make ``build(cfg, grid, polar, image_size)`` available as ``model.variant``."""

    def wrap(build: Builder) -> Builder:
        VARIANTS[name] = Variant(name, label, build)
        return build

    return wrap


def _range_decoder(cfg: ModelConfig, polar: PolarConfig, range_mode: str = "causal",
                   angular: str = "local") -> RangeDecoder:
    _, ranges = polar_bin_centres(polar)
    step = 2 * math.radians(polar.azimuth_max_deg) / polar.num_azimuth
    return RangeDecoder(cfg.embed_dim, cfg.dilations, cfg.decoder_kernel, range_mode, angular,
                        ranges, step, cfg.metric_length_scale_m)


@register_variant("aquabev", "AquaBEV")
def _build_aquabev(cfg, grid, polar, image_size):
    return PolarBEVModel(cfg, grid, polar, image_size, _range_decoder(cfg, polar))


@register_variant("polar", "Polar decoder")
def _build_polar(cfg, grid, polar, image_size):
    decoder = SpatialDecoder(cfg.embed_dim, cfg.dilations, cfg.decoder_kernel)
    return PolarBEVModel(cfg, grid, polar, image_size, decoder)


@register_variant("cartesian", "Cartesian decoder")
def _build_cartesian(cfg, grid, polar, image_size):
    return CartesianBEVModel(cfg, grid, polar, image_size)


@register_variant("polar_survival", "Polar + Survival supervision")
def _build_survival(cfg, grid, polar, image_size):
    return PolarBEVModel(cfg, grid, polar, image_size, _range_decoder(cfg, polar), cfg.survival_weight)


@register_variant("polar_metric_angular", "Polar + Metric angular coupling")
def _build_metric(cfg, grid, polar, image_size):
    return PolarBEVModel(cfg, grid, polar, image_size, _range_decoder(cfg, polar, angular="metric"))


@register_variant("polar_full_context", "Polar + Full range context")
def _build_full_context(cfg, grid, polar, image_size):
    return PolarBEVModel(cfg, grid, polar, image_size, _range_decoder(cfg, polar, range_mode="full_context"))


@register_variant("prior", "Prior (per-cell frequency)")
def _build_prior(cfg, grid, polar, image_size):
    return PriorModel(grid, polar)


def model_polar(cfg: ModelConfig, polar: PolarConfig) -> PolarConfig:
    """The shard's polar sector with the model's number of bins."""
    return dataclasses.replace(polar, num_azimuth=cfg.num_azimuth, num_range=cfg.num_range)


def build_model(cfg: ModelConfig, grid: GridConfig, polar: PolarConfig, image_size: tuple[int, int]) -> BevModel:
    """Build ``cfg.variant`` for the shard geometry ``grid`` / ``polar`` and input ``(H, W)``."""
    variant = VARIANTS.get(cfg.variant)
    if variant is None:
        raise ConfigError(f"model.variant: unknown {cfg.variant!r}; registered: {', '.join(sorted(VARIANTS))}")
    return variant.build(cfg, grid, model_polar(cfg, polar), image_size)
