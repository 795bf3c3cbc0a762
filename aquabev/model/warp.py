"""Differentiable polar -> Cartesian warp of BEV logits (``grid_sample``).

Polar logits ``(B, A, R)``: azimuth bin a covers ``[-az_max + a * dtheta, ... + dtheta)``
(positive azimuth = left, REP-103), range bin k covers ``[r_min + k * dr, ... + dr)``.
Cartesian cell (i, j) has centre ``x = x_min + (i + 0.5) res`` (forward),
``y = y_min + (j + 0.5) res`` (left, so larger j is further left). Each cell samples the polar
map bilinearly at ``(theta, r) = (atan2(y, x), hypot(x, y))``. Cells whose centre lies outside
the sector are flagged in ``valid`` and must be masked out of loss and metrics; the sector is
the store's (``uscenes_tools.masks.sector_mask``, one definition for targets, model and metrics).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from uscenes_tools import masks
from uscenes_tools.config import GridConfig, PolarConfig


def cell_centres(grid: GridConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """``x`` ``(X, Y)`` and ``y`` ``(X, Y)`` float64 metres of every Cartesian cell centre."""
    x, y = masks.cell_centres(grid)
    return torch.from_numpy(x), torch.from_numpy(y)


def sector_mask(grid: GridConfig, polar: PolarConfig) -> torch.Tensor:
    """``(X, Y)`` bool: cell centre inside the polar sector, as the targets define it."""
    return torch.from_numpy(masks.sector_mask(grid, polar))


def sampling_grid(grid: GridConfig, polar: PolarConfig) -> torch.Tensor:
    """``(X, Y, 2)`` float32 ``grid_sample`` coordinates into a ``(A, R)`` polar map.

    With ``align_corners=False``, -1 and +1 are the outer edges of the first and last bin,
    so an edge-based bin layout maps linearly: last dim is (range -> width, azimuth -> height).
    """
    x, y = cell_centres(grid)
    r = torch.hypot(x, y)
    theta = torch.atan2(y, x)
    half = math.radians(polar.azimuth_max_deg)
    u = 2.0 * (r - polar.range_min) / (polar.range_max - polar.range_min) - 1.0
    v = theta / half
    return torch.stack([u, v], dim=-1).float()


class PolarToCartesian(nn.Module):
    """``(B, A, R)`` polar logits -> ``(B, X, Y)`` Cartesian logits; ``valid`` ``(X, Y)`` bool.

    The sampling grid is computed once from the grid spec and kept as a buffer.
    """

    def __init__(self, grid: GridConfig, polar: PolarConfig) -> None:
        super().__init__()
        self.register_buffer("grid", sampling_grid(grid, polar).unsqueeze(0), persistent=False)
        self.register_buffer("valid", sector_mask(grid, polar), persistent=False)

    def forward(self, polar_logits: torch.Tensor) -> torch.Tensor:
        b = polar_logits.shape[0]
        grid = self.grid.to(polar_logits.dtype).expand(b, -1, -1, -1)
        # "border" keeps out-of-sector cells finite; they are masked by ``valid`` anyway.
        out = F.grid_sample(polar_logits.unsqueeze(1), grid, mode="bilinear",
                            padding_mode="border", align_corners=False)
        return out.squeeze(1)


def cartesian_to_polar(values: torch.Tensor, grid: GridConfig, polar: PolarConfig) -> torch.Tensor:
    """``(X, Y)`` Cartesian map -> ``(A, R)`` values at the polar bin centres (bilinear), the
    inverse direction of ``PolarToCartesian`` (used to start polar biases at a Cartesian prior)."""
    from .polar import polar_bin_centres

    azimuth, ranges = polar_bin_centres(polar)
    theta, r = torch.meshgrid(azimuth.double(), ranges.double(), indexing="ij")
    x, y = r * torch.cos(theta), r * torch.sin(theta)
    u = 2.0 * (y - grid.y_min) / (grid.y_max - grid.y_min) - 1.0  # width axis = j = y
    v = 2.0 * (x - grid.x_min) / (grid.x_max - grid.x_min) - 1.0  # height axis = i = x
    sample_at = torch.stack([u, v], dim=-1).float().unsqueeze(0)
    out = F.grid_sample(values.float()[None, None], sample_at, mode="bilinear",
                        padding_mode="border", align_corners=False)
    return out[0, 0]
