"""Fixed sinusoidal positional encodings (no parameters, any size)."""

from __future__ import annotations

import math

import torch


def sincos(values: torch.Tensor, dim: int, scale: float = 1.0) -> torch.Tensor:
    """(N,) positions -> (N, dim) float32 encoding ``[sin(v w_k), cos(v w_k)]``.

    Frequencies ``w_k`` are geometric from ``1 / scale`` (one period over ``2 pi scale``) up to
    ``1000 / scale``, so positions a fraction of ``scale`` apart stay distinguishable.
    """
    if dim % 2:
        raise ValueError(f"sincos encoding needs an even dim, got {dim}")
    k = torch.arange(dim // 2, dtype=torch.float32)
    freqs = torch.exp(k * (math.log(1000.0) / max(dim // 2 - 1, 1))) / scale
    angles = values.float()[:, None] * freqs[None, :]
    return torch.cat([angles.sin(), angles.cos()], dim=1)


def sincos_2d(rows: torch.Tensor, cols: torch.Tensor, dim: int, scale: float = 1.0) -> torch.Tensor:
    """Row and column coordinates (R,), (C,) -> (R * C, dim) encoding, row-major.

    Half the channels encode the row coordinate, half the column coordinate.
    """
    if dim % 4:
        raise ValueError(f"2-D sincos encoding needs dim divisible by 4, got {dim}")
    enc_r = sincos(rows, dim // 2, scale)
    enc_c = sincos(cols, dim // 2, scale)
    grid_r = enc_r[:, None, :].expand(len(rows), len(cols), dim // 2)
    grid_c = enc_c[None, :, :].expand(len(rows), len(cols), dim // 2)
    return torch.cat([grid_r, grid_c], dim=2).reshape(len(rows) * len(cols), dim)
