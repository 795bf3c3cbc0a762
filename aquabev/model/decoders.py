"""Decoders of the query field: the causal range decoder of AquaBEV and its ablations.

All decoders map a field ``(B, C, A, R)`` (azimuth x range for polar fields, x x y for the
Cartesian ablation) to a field of the same shape. Normalisation is a per-cell LayerNorm over
channels only (``ChannelNorm``): batch or group statistics would mix information across
ranges and break causality.

``RangeDecoder`` (AquaBEV): four gated convolution blocks along range, dilations 1, 2, 4, 8,
each followed by a lightweight angular interaction between neighbouring azimuth bins at the
same range. With ``causal`` range convolutions the output at range bin r depends only on bins
r' <= r, within a receptive field of ``1 + sum((k - 1) * d)`` bins; ``full_context`` adds a
causal prefix mean in every block so each output sees *all* nearer bins.

``SpatialDecoder`` (Cartesian and polar ablations): the conventional 2-D decoder that treats
both axes alike (same gated blocks, k x k kernels, centred).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

RANGE_MODES = ("causal", "full_context")
ANGULAR_MODES = ("local", "metric")


class ChannelNorm(nn.Module):
    """LayerNorm over channels at every cell of ``(B, C, H, W)``; never mixes cells.

    The result is made contiguous again: a permuted (channels-last) tensor makes the next
    convolution run channels-last, and a depthwise (C, 1, 3, 1) weight then gets a gradient whose
    strides differ from the parameter's, which DDP reports as "grad strides do not match bucket
    view strides" and answers with a copy per step.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2).contiguous()


class GatedConvBlock(nn.Module):
    """``h + W_out(tanh(a) * sigmoid(b))`` with ``[a, b] = conv(norm(h))`` (WaveNet gating).

    ``kernel`` and ``dilation`` are (azimuth, range) pairs; ``causal_range`` pads range on the
    near side only, so output bin r sees input bins r - (k - 1) d .. r.
    """

    def __init__(self, dim: int, kernel: tuple[int, int], dilation: tuple[int, int], causal_range: bool) -> None:
        super().__init__()
        self.norm = ChannelNorm(dim)
        self.conv = nn.Conv2d(dim, 2 * dim, kernel, dilation=dilation)
        self.out = nn.Conv2d(dim, dim, 1)
        pad_a = (kernel[0] - 1) * dilation[0]
        pad_r = (kernel[1] - 1) * dilation[1]
        near, far = (pad_r, 0) if causal_range else (pad_r // 2, pad_r - pad_r // 2)
        self.padding = (near, far, pad_a // 2, pad_a - pad_a // 2)  # F.pad order: last dim first

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        a, b = self.conv(F.pad(self.norm(h), self.padding)).chunk(2, dim=1)
        return h + self.out(torch.tanh(a) * torch.sigmoid(b))


class AngularInteraction(nn.Module):
    """Exchange between neighbouring azimuth bins at the same range.

    Depthwise 3-tap convolution along azimuth (zero padding: the sector's two edges are not
    neighbours), GELU, pointwise mixing, residual.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm = ChannelNorm(dim)
        self.along_azimuth = nn.Conv2d(dim, dim, (3, 1), padding=(1, 0), groups=dim)
        self.mix = nn.Conv2d(dim, dim, 1)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return h + self.mix(F.gelu(self.along_azimuth(self.norm(h))))


class MetricAngularCoupling(nn.Module):
    """Angular interaction whose neighbour weight depends on the metric arc between bins.

    Neighbouring azimuth bins at range r are ``r * dtheta`` metres apart; the neighbour taps
    are scaled by ``exp(-(r dtheta / l)^2)`` with a learned length ``l``, so near bins (close
    together) couple strongly and far bins (metres apart) weakly.
    """

    def __init__(self, dim: int, range_centres: torch.Tensor, azimuth_step: float, length_scale: float) -> None:
        super().__init__()
        self.norm = ChannelNorm(dim)
        self.centre = nn.Parameter(torch.ones(dim, 1, 1))
        self.left = nn.Parameter(torch.full((dim, 1, 1), 0.5))
        self.right = nn.Parameter(torch.full((dim, 1, 1), 0.5))
        self.log_length = nn.Parameter(torch.tensor(math.log(length_scale)))
        self.register_buffer("arc", (range_centres * azimuth_step).view(1, 1, 1, -1), persistent=False)
        self.mix = nn.Conv2d(dim, dim, 1)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        x = self.norm(h)
        coupling = torch.exp(-((self.arc / self.log_length.exp()) ** 2))  # (1, 1, 1, R)
        lower = F.pad(x, (0, 0, 1, 0))[:, :, :-1]  # value of bin a - 1 at bin a
        upper = F.pad(x, (0, 0, 0, 1))[:, :, 1:]  # value of bin a + 1 at bin a
        y = self.centre * x + coupling * (self.left * lower + self.right * upper)
        return h + self.mix(F.gelu(y))


class RangePrefixContext(nn.Module):
    """Causal full-range context: each bin receives the mean of all bins at nearer or equal
    range (same azimuth), ``h + W(cumsum(norm(h)) / count)``."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm = ChannelNorm(dim)
        self.mix = nn.Conv2d(dim, dim, 1)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        x = self.norm(h)
        count = torch.arange(1, x.shape[-1] + 1, device=x.device, dtype=x.dtype)
        return h + self.mix(torch.cumsum(x, dim=-1) / count)


class RangeDecoder(nn.Module):
    """AquaBEV's causal range decoder ``(B, C, A, R) -> (B, C, A, R)``, range index 0 nearest.

    ``range_mode``: "causal" (finite receptive field ``1 + sum((k-1) d)``) or "full_context"
    (sees every nearer bin). ``angular``: "local" (learned 3-tap) or "metric"
    (``MetricAngularCoupling``, which needs ``range_centres`` and ``azimuth_step``).
    """

    def __init__(self, dim: int, dilations: tuple[int, ...], kernel: int, range_mode: str = "causal",
                 angular: str = "local", range_centres: torch.Tensor | None = None,
                 azimuth_step: float = 0.0, length_scale: float = 0.3) -> None:
        super().__init__()
        if range_mode not in RANGE_MODES or angular not in ANGULAR_MODES:
            raise ValueError(f"range_mode in {RANGE_MODES}, angular in {ANGULAR_MODES}; got {range_mode}, {angular}")
        layers: list[nn.Module] = []
        for d in dilations:
            layers.append(GatedConvBlock(dim, (1, kernel), (1, d), causal_range=True))
            if range_mode == "full_context":
                layers.append(RangePrefixContext(dim))
            if angular == "metric":
                layers.append(MetricAngularCoupling(dim, range_centres, azimuth_step, length_scale))
            else:
                layers.append(AngularInteraction(dim))
        self.layers = nn.Sequential(*layers)
        self.receptive_field = None if range_mode == "full_context" else 1 + sum((kernel - 1) * d for d in dilations)

    def forward(self, field: torch.Tensor) -> torch.Tensor:
        return self.layers(field)


class SpatialDecoder(nn.Module):
    """Conventional 2-D decoder ``(B, C, H, W) -> (B, C, H, W)``: gated k x k blocks with the
    same dilations in both axes, centred (non-causal)."""

    def __init__(self, dim: int, dilations: tuple[int, ...], kernel: int) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            *(GatedConvBlock(dim, (kernel, kernel), (d, d), causal_range=False) for d in dilations)
        )

    def forward(self, field: torch.Tensor) -> torch.Tensor:
        return self.layers(field)


def prior_logits(frequency: torch.Tensor, eps: float = 0.02) -> torch.Tensor:
    """``logit(frequency)`` clamped to ``[eps, 1 - eps]``: a start the optimiser can leave (a
    never-occupied cell would otherwise start at -inf). The sign, and so the 0.5-threshold
    decision, is the prior's."""
    return torch.logit(frequency.float().clamp(eps, 1 - eps))


class OccupancyHead(nn.Module):
    """Per-cell prediction head ``(B, C, H, W) -> (B, H, W)`` logits: 1x1 convolutions plus a
    learned bias per output cell ``(H, W)``.

    The shared bias starts at ``initial_logit`` (occupancy is rare; starting at p = 0.5 wastes
    the first epoch unlearning it) and the per-cell bias at 0, unless ``set_cell_prior`` starts
    it at the training set's per-cell occupancy (``train.init_from_prior``).
    """

    def __init__(self, dim: int, shape: tuple[int, int], initial_logit: float = -2.0) -> None:
        super().__init__()
        self.norm = ChannelNorm(dim)
        self.hidden = nn.Conv2d(dim, dim // 2, 1)
        self.logit = nn.Conv2d(dim // 2, 1, 1)
        self.cell_bias = nn.Parameter(torch.zeros(shape))
        nn.init.constant_(self.logit.bias, initial_logit)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.logit(F.gelu(self.hidden(self.norm(h)))).squeeze(1) + self.cell_bias

    @torch.no_grad()
    def clear_biases(self) -> None:
        """Shared and per-cell bias to 0: the head then outputs only its image-dependent part."""
        self.logit.bias.zero_()
        self.cell_bias.zero_()

    @torch.no_grad()
    def set_cell_prior(self, frequency: torch.Tensor) -> None:
        """Start the per-cell bias at ``prior_logits(frequency)``, ``frequency`` ``(H, W)`` in
        [0, 1], and the shared bias at 0: the image-dependent part is learned on top.

        The last layer's weights keep their random init on purpose. Zeroing them makes the
        untrained model the prior exactly, but with a randomly initialised encoder it also
        stalls learning: the gradient reaching the features is proportional to those weights,
        which then flip sign step by step while the features carry no signal yet (measured:
        after 400 steps the weights were ~0.007 and the training loss had not moved)."""
        self.clear_biases()
        self.cell_bias.copy_(prior_logits(frequency))
