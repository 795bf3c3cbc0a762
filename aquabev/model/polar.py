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

    def forward(self, queries: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        b, q_len, dim = queries.shape
        heads, head_dim = self.num_heads, dim // self.num_heads
        q = self.to_q(self.norm_q(queries)).view(b, q_len, heads, head_dim).transpose(1, 2)
        kv = self.to_kv(self.norm_kv(tokens)).view(b, tokens.shape[1], 2, heads, head_dim)
        k, v = kv.permute(2, 0, 3, 1, 4)
        attended = F.scaled_dot_product_attention(q, k, v)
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

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        queries = (self.query + self.position).unsqueeze(0).expand(tokens.shape[0], -1, -1)
        for layer in self.layers:
            queries = layer(queries, tokens)
        field = self.norm(queries)
        return field.transpose(1, 2).reshape(tokens.shape[0], -1, self.rows, self.cols)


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
