"""AquaBEV and its Table 2 ablations: encoder -> polar (or Cartesian) query field -> decoder ->
BEV logits. They share one network family and one table of hyper-parameters,
``[model.aquabev]`` (``aquabev.hparams.AquaBEVParams``, ``cfg.params`` here).

Registered: ``aquabev`` (polar queries + causal range decoder), ``polar`` (polar queries +
conventional 2-D decoder), ``cartesian`` (Cartesian queries + 2-D decoder, no warp),
``polar_survival``, ``polar_metric_angular``, ``polar_full_context`` (AquaBEV's causal
decoder plus survival supervision, metric angular coupling, or full range context).
"""

from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn.functional as F
from torch import nn

from uscenes_tools.config import GridConfig, PolarConfig

from ..config import ModelConfig
from ..geometry import CameraGeometry
from ..hparams import AquaBEVParams
from ..losses import survival_loss
from .decoders import OccupancyHead, RangeDecoder, SpatialDecoder, prior_logits
from .encoder import ImageEncoder
from .gate import GateHead
from .interface import BevModel, BevOutput
from .polar import (
    AzimuthAttentionPrior,
    QueryField,
    cartesian_positions,
    polar_bin_centres,
    polar_positions,
    polar_query_init,
)
from .registry import register_variant
from .warp import PolarToCartesian, cartesian_to_polar


class PolarBEVModel(BevModel):
    """Encoder -> polar query field (A x R) -> decoder -> head -> polar logits -> warp."""

    def __init__(self, cfg: ModelConfig, grid: GridConfig, polar: PolarConfig,
                 image_size: tuple[int, int], decoder: nn.Module, survival_weight: float = 0.0) -> None:
        super().__init__(grid, polar)
        hp: AquaBEVParams = cfg.params
        self.encoder = ImageEncoder.from_config(cfg, image_size)
        self.field = QueryField(polar.num_azimuth, polar.num_range, polar_positions(polar, cfg.embed_dim),
                                cfg.num_heads, cfg.num_cross_layers, cfg.mlp_ratio,
                                query_init=polar_query_init(polar, cfg.embed_dim))
        self.attention_prior = AzimuthAttentionPrior(polar, cfg.num_heads) if hp.azimuth_attention_prior else None
        self.decoder = decoder
        self.head = OccupancyHead(cfg.embed_dim, (polar.num_azimuth, polar.num_range))
        self.warp = PolarToCartesian(grid, polar)
        self.survival_weight = survival_weight
        self.cartesian_bias = nn.Parameter(torch.zeros(grid.shape)) if hp.cartesian_cell_bias else None
        # The fallback to the prior (``prior_gate``, an option beyond the paper, ``gate.py``): a
        # gate head per polar cell, and the training prior's logits, fixed.
        self.gate = (GateHead(cfg.embed_dim, (polar.num_azimuth, polar.num_range), gain=hp.prior_gate_gain,
                              visibility_bands=hp.prior_gate_visibility_bands) if hp.prior_gate else None)
        if self.gate is not None:
            self.register_buffer("prior_logits", torch.zeros(grid.shape))

    def init_from_prior(self, frequency: torch.Tensor) -> None:
        if self.gate is not None:
            self.prior_logits.copy_(prior_logits(frequency))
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
        features = self.decoder(self.field(tokens, prior))
        polar_logits = self.head(features)
        logits = self.warp(polar_logits)
        if self.cartesian_bias is not None:
            logits = logits + self.cartesian_bias
        if self.gate is None:
            return BevOutput(logits=logits, polar_logits=polar_logits)
        gate = torch.sigmoid(self.warp(self.gate(features, images)))
        gated = self.prior_logits + gate * (logits - self.prior_logits)
        return BevOutput(logits=gated, polar_logits=polar_logits, aux={"gate": gate, "image_logits": logits})

    def auxiliary_losses(self, output: BevOutput, target: torch.Tensor, weight: torch.Tensor
                         ) -> dict[str, tuple[float, torch.Tensor]]:
        if self.survival_weight <= 0:
            return {}
        return {"survival": (self.survival_weight, survival_loss(output.polar_logits, self.warp, weight))}


class CartesianBEVModel(BevModel):
    """Encoder -> Cartesian query field (X/s x Y/s) -> 2-D decoder -> head -> upsampled logits."""

    def __init__(self, cfg: ModelConfig, grid: GridConfig, polar: PolarConfig, image_size: tuple[int, int]) -> None:
        super().__init__(grid, polar)
        hp: AquaBEVParams = cfg.params
        rows, cols, position = cartesian_positions(grid, hp.cartesian_stride, cfg.embed_dim)
        self.encoder = ImageEncoder.from_config(cfg, image_size)
        self.field = QueryField(rows, cols, position, cfg.num_heads, cfg.num_cross_layers, cfg.mlp_ratio)
        self.decoder = SpatialDecoder(cfg.embed_dim, hp.dilations, hp.decoder_kernel)
        self.head = OccupancyHead(cfg.embed_dim, (rows, cols))
        self.stride = hp.cartesian_stride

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


def model_polar(params: AquaBEVParams, polar: PolarConfig) -> PolarConfig:
    """The shard's polar sector with the model's number of bins."""
    return dataclasses.replace(polar, num_azimuth=params.num_azimuth, num_range=params.num_range)


def _range_decoder(cfg: ModelConfig, polar: PolarConfig, range_mode: str = "causal",
                   angular: str = "local") -> RangeDecoder:
    hp: AquaBEVParams = cfg.params
    _, ranges = polar_bin_centres(polar)
    step = 2 * math.radians(polar.azimuth_max_deg) / polar.num_azimuth
    return RangeDecoder(cfg.embed_dim, hp.dilations, hp.decoder_kernel, range_mode, angular,
                        ranges, step, hp.metric_length_scale_m)


# The builders make the decoder before the model (an argument is evaluated first), so a seeded
# init draws the decoder's weights before the encoder's: keep that order, or every seeded
# network changes (tests/model/data/golden_configs.json).


@register_variant("aquabev", "AquaBEV")
def _build_aquabev(cfg, grid, polar, image_size):
    polar = model_polar(cfg.params, polar)
    return PolarBEVModel(cfg, grid, polar, image_size, _range_decoder(cfg, polar))


@register_variant("polar", "Polar decoder")
def _build_polar(cfg, grid, polar, image_size):
    decoder = SpatialDecoder(cfg.embed_dim, cfg.params.dilations, cfg.params.decoder_kernel)
    return PolarBEVModel(cfg, grid, model_polar(cfg.params, polar), image_size, decoder)


@register_variant("cartesian", "Cartesian decoder")
def _build_cartesian(cfg, grid, polar, image_size):
    return CartesianBEVModel(cfg, grid, model_polar(cfg.params, polar), image_size)


@register_variant("polar_survival", "Polar + Survival supervision")
def _build_survival(cfg, grid, polar, image_size):
    polar = model_polar(cfg.params, polar)
    return PolarBEVModel(cfg, grid, polar, image_size, _range_decoder(cfg, polar), cfg.params.survival_weight)


@register_variant("polar_metric_angular", "Polar + Metric angular coupling")
def _build_metric(cfg, grid, polar, image_size):
    polar = model_polar(cfg.params, polar)
    return PolarBEVModel(cfg, grid, polar, image_size, _range_decoder(cfg, polar, angular="metric"))


@register_variant("polar_full_context", "Polar + Full range context")
def _build_full_context(cfg, grid, polar, image_size):
    polar = model_polar(cfg.params, polar)
    return PolarBEVModel(cfg, grid, polar, image_size, _range_decoder(cfg, polar, range_mode="full_context"))


