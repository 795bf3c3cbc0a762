"""Learned BEV queries refined by cross-attention to the image tokens.

One learned query per output cell (per polar cell for AquaBEV, per Cartesian cell for the
Cartesian ablation) plus a fixed positional encoding of the cell's metric position. The
queries never attend to each other: every cell gathers image evidence independently, and all
interaction between cells is left to the decoder (which is where causality along range is
imposed).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from uscenes_tools.config import GridConfig, PolarConfig

from .posenc import sincos, sincos_2d


class CrossAttentionLayer(nn.Module):
    """Pre-norm cross-attention (queries -> image tokens) and an MLP, both residual.

    queries ``(B, Q, C)``, tokens ``(B, N, C)`` -> ``(B, Q, C)``.
    """

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.to_q = nn.Linear(dim, dim)
        self.to_kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)
        hidden = int(dim * mlp_ratio)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, queries: torch.Tensor, tokens: torch.Tensor,
                attn_prior: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """``attn_prior``: optional extra (query, key) channels whose dot product is added to the
        attention logits unscaled, shapes broadcastable to ``(B, heads, Q, e)`` and
        ``(B, heads, N, e)`` (see ``AzimuthAttentionPrior``)."""
        b, q_len, dim = queries.shape
        heads, head_dim = self.num_heads, dim // self.num_heads
        q = self.to_q(self.norm_q(queries)).view(b, q_len, heads, head_dim).transpose(1, 2)
        kv = self.to_kv(self.norm_kv(tokens)).view(b, tokens.shape[1], 2, heads, head_dim)
        k, v = kv.permute(2, 0, 3, 1, 4)
        scale = head_dim ** -0.5
        if attn_prior is not None:
            q_extra, k_extra = (t.to(q.dtype) for t in attn_prior)
            q = torch.cat([q, (q_extra / scale).expand(b, heads, q_len, -1)], dim=-1)
            k = torch.cat([k, k_extra.expand(b, heads, k.shape[2], -1)], dim=-1)
            # Values padded to the same width: the fused CPU kernels need it (measured 3.3x faster).
            v = F.pad(v, (0, q.shape[-1] - head_dim))
        attended = F.scaled_dot_product_attention(q, k, v, scale=scale)[..., :head_dim]
        queries = queries + self.out(attended.transpose(1, 2).reshape(b, q_len, dim))
        return queries + self.mlp(self.norm_mlp(queries))


class QueryField(nn.Module):
    """Learned queries on a ``(rows, cols)`` grid -> refined field ``(B, C, rows, cols)``.

    ``position`` ``(rows * cols, C)`` is the fixed encoding of each cell's metric position
    (row-major), added to the learned query once before the first layer. ``query_init``
    ``(rows * cols, C)``, if given, is where the learned queries start (plus small noise).
    """

    def __init__(self, rows: int, cols: int, position: torch.Tensor, num_heads: int,
                 num_layers: int, mlp_ratio: float, query_init: torch.Tensor | None = None) -> None:
        super().__init__()
        dim = position.shape[1]
        self.rows, self.cols = rows, cols
        start = torch.randn(rows * cols, dim) * 0.02
        self.query = nn.Parameter(start if query_init is None else start + query_init.float())
        self.register_buffer("position", position.float(), persistent=False)
        self.layers = nn.ModuleList(CrossAttentionLayer(dim, num_heads, mlp_ratio) for _ in range(num_layers))
        self.norm = nn.LayerNorm(dim)

    def forward(self, tokens: torch.Tensor,
                attn_prior: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        queries = (self.query + self.position).unsqueeze(0).expand(tokens.shape[0], -1, -1)
        for layer in self.layers:
            queries = layer(queries, tokens, attn_prior)
        field = self.norm(queries)
        return field.transpose(1, 2).reshape(tokens.shape[0], -1, self.rows, self.cols)


class AzimuthAttentionPrior(nn.Module):
    """Learned attention logits that start every polar query looking at the image columns of
    its own azimuth: ``-w_h (c_n - u(a))^2`` for head ``h``, token column ``c_n`` in [0, 1]
    (left to right) and ``u(a) = 0.5 - 0.5 g a / a_max``.

    It assumes only what the polar warp's "left is left" already does: the camera looks where
    the sonar looks, so a larger (more leftward) azimuth lies further left in the image. The gain
    ``g`` (how much of the image the sector spans) and each head's sharpness ``w_h`` are learned;
    half the heads start sharp (a Gaussian of ``sigma`` image widths), the rest start without a
    bias and keep the whole image in view. Without it a randomly initialised model must first
    discover the column-azimuth correspondence through the query and key projections.

    The bias is applied as two extra query/key channels, not as an additive mask: up to a
    per-query constant (which softmax ignores) ``-w (c - u)^2 = [2 w u, -w] . [c, c^2]``. A
    learned additive mask would make PyTorch's attention backward materialise a
    ``(B, heads, Q, N)`` gradient, which made the attention 3.3x slower on CPU (measured).
    """

    def __init__(self, polar: PolarConfig, num_heads: int, sigma: float = 0.1) -> None:
        super().__init__()
        azimuth, _ = polar_bin_centres(polar)
        self.register_buffer("azimuth", azimuth / math.radians(polar.azimuth_max_deg), persistent=False)
        self.num_range = polar.num_range
        sharp = math.log(math.expm1(1.0 / (2 * sigma ** 2)))  # softplus^-1 of 1 / (2 sigma^2)
        start = torch.full((num_heads,), -12.0)  # softplus(-12) ~ 6e-6: no bias
        start[: max(1, num_heads // 2)] = sharp
        self.raw_sharpness = nn.Parameter(start)
        self.gain = nn.Parameter(torch.ones(()))

    def forward(self, token_columns: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Token columns ``(N,)`` in [0, 1] -> (query channels ``(1, heads, A * R, 2)``, key
        channels ``(1, 1, N, 2)``), queries azimuth-major like the polar field (every range bin
        of an azimuth shares its row)."""
        centre = 0.5 - 0.5 * self.gain * self.azimuth  # (A,)
        w = F.softplus(self.raw_sharpness)[:, None]  # (H, 1)
        q = torch.stack([2 * w * centre[None, :], -w.expand(-1, centre.shape[0])], dim=-1)  # (H, A, 2)
        heads, a, _ = q.shape
        q = q[:, :, None, :].expand(heads, a, self.num_range, 2).reshape(1, heads, a * self.num_range, 2)
        c = token_columns.to(q.dtype)
        return q, torch.stack([c, c * c], dim=-1)[None, None]

    def bias(self, token_columns: torch.Tensor) -> torch.Tensor:
        """The same logits as an explicit ``(1, heads, A * R, N)`` additive bias (for tests and
        plots; softmax-equivalent to ``forward``)."""
        q, k = self.forward(token_columns)
        return q @ k.transpose(-1, -2)


def polar_bin_centres(polar: PolarConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Azimuth centres ``(A,)`` in radians (ascending: index 0 is the rightmost, -azimuth_max)
    and range centres ``(R,)`` in metres (ascending: index 0 is the nearest)."""
    half = math.radians(polar.azimuth_max_deg)
    az_step = 2 * half / polar.num_azimuth
    r_step = (polar.range_max - polar.range_min) / polar.num_range
    azimuth = -half + (torch.arange(polar.num_azimuth, dtype=torch.float64) + 0.5) * az_step
    ranges = polar.range_min + (torch.arange(polar.num_range, dtype=torch.float64) + 0.5) * r_step
    return azimuth.float(), ranges.float()


def polar_positions(polar: PolarConfig, dim: int) -> torch.Tensor:
    """Range positional encoding of every polar cell ``(A * R, C)``, azimuth-major.

    The encoding of the bin's range in metres fills the second half of the channels; the first
    half is left to the learned query (``polar_query_init``).
    """
    _, ranges = polar_bin_centres(polar)
    enc = torch.zeros(polar.num_range, dim)
    enc[:, dim // 2:] = sincos(ranges, dim - dim // 2, scale=polar.range_max / math.pi)
    return enc.unsqueeze(0).expand(polar.num_azimuth, -1, -1).reshape(-1, dim)


def polar_query_init(polar: PolarConfig, dim: int) -> torch.Tensor:
    """Starting point of the learned per-cell queries ``(A * R, C)``: the encoding of the bin's
    azimuth in the first half of the channels.

    The queries are free to learn anything; starting them at their azimuth lets a short
    training tell left from right at once instead of first having to break the symmetry of
    small random queries (measured on the CPU proof: without it the tiny model predicts rings
    of constant range).
    """
    azimuth, _ = polar_bin_centres(polar)
    half = math.radians(polar.azimuth_max_deg)
    enc = torch.zeros(polar.num_azimuth, dim)
    enc[:, : dim // 2] = sincos(azimuth, dim // 2, scale=2 * half / math.pi)
    return enc.unsqueeze(1).expand(-1, polar.num_range, -1).reshape(-1, dim)


def cartesian_positions(grid: GridConfig, stride: int, dim: int) -> tuple[int, int, torch.Tensor]:
    """(rows, cols, ``(rows * cols, C)``) encoding of cell centres (x, y) in metres at ``stride``."""
    rows, cols = (math.ceil(n / stride) for n in grid.shape)
    step = grid.resolution * stride
    x = grid.x_min + (torch.arange(rows, dtype=torch.float32) + 0.5) * step
    y = grid.y_min + (torch.arange(cols, dtype=torch.float32) + 0.5) * step
    extent = max(grid.x_max - grid.x_min, grid.y_max - grid.y_min)
    return rows, cols, sincos_2d(x, y, dim, scale=extent / math.pi)
