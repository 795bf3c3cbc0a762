"""Shared lifting pieces of the projection-based baselines: one bilinear sampler and one
deformable sampling module (the pure-PyTorch form of multi-scale deformable attention).

Projection itself is ``aquabev.geometry.project_points`` (points behind the camera masked
before the division). Every image read of every baseline goes through ``sample_bilinear``, so a
test can record where a model looks (``record_sampling``) and compare it with the projection
of the model's reference points.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import nn

_RECORDERS: list[list[tuple[str, torch.Tensor]]] = []


@contextmanager
def record_sampling() -> Iterator[list[tuple[str, torch.Tensor]]]:
    """Collect ``(tag, locations)`` of every ``sample_bilinear`` / ``record`` call inside."""
    calls: list[tuple[str, torch.Tensor]] = []
    _RECORDERS.append(calls)
    try:
        yield calls
    finally:
        _RECORDERS.remove(calls)


def record(tag: str, value: torch.Tensor) -> None:
    """Hand ``value`` to the active recorders (no cost without one)."""
    for calls in _RECORDERS:
        calls.append((tag, value.detach().clone()))


def sample_bilinear(features: torch.Tensor, locations: torch.Tensor, tag: str = "image") -> torch.Tensor:
    """``features`` ``(B, C, H, W)``, ``locations`` ``(B, N, P, 2)`` normalised (``grid_sample``
    convention, -1 / +1 the edges) -> ``(B, C, N, P)``; zeros outside the map."""
    record(tag, locations)
    return F.grid_sample(features, locations.to(features.dtype), mode="bilinear", padding_mode="zeros",
                         align_corners=False)


class DeformableSampler(nn.Module):
    """Deformable attention without the CUDA kernel (Deformable DETR, BEVFormer's SCA / TSA).

    Every query has ``anchors`` reference locations per level (a pillar of heights projected
    into the image, say); around each, ``points`` sampling offsets per head are learned from
    the query, and softmax weights over all (level, anchor, point) of a head. Values are read
    with ``sample_bilinear`` (zero outside the map); an anchor marked invalid (behind the
    camera, outside the image) contributes nothing. Offsets are in pixels of each level.

    ``forward(query (B, N, C), reference (B, N, Z, 2) or (B, N, L, Z, 2), valid (B, N, Z) or
    (B, N, L, Z) or None, values [(B, C, H_l, W_l)] * L) -> (B, N, C)``.
    """

    def __init__(self, dim: int, heads: int, levels: int, anchors: int = 1, points: int = 4,
                 tag: str = "image") -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} is not divisible by heads {heads}")
        self.dim, self.heads, self.levels, self.anchors, self.points, self.tag = dim, heads, levels, anchors, points, tag
        self.offsets = nn.Linear(dim, heads * levels * anchors * points * 2)
        self.weights = nn.Linear(dim, heads * levels * anchors * points)
        self.value = nn.Linear(dim, dim)
        self.out = nn.Linear(dim, dim)
        self.reset_offsets()
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)

    @torch.no_grad()
    def reset_offsets(self) -> None:
        """Deformable DETR's start: head h looks along direction 2 pi h / heads, point p at p + 1
        pixels, so the heads cover a neighbourhood before anything is learned."""
        nn.init.zeros_(self.offsets.weight)
        angles = torch.arange(self.heads, dtype=torch.float32) * (2 * math.pi / self.heads)
        direction = torch.stack([angles.cos(), angles.sin()], -1)
        direction = direction / direction.abs().amax(-1, keepdim=True)
        grid = direction.view(self.heads, 1, 1, 1, 2).repeat(1, self.levels, self.anchors, self.points, 1)
        grid = grid * torch.arange(1, self.points + 1, dtype=torch.float32).view(1, 1, 1, -1, 1)
        self.offsets.bias.copy_(grid.flatten())

    @torch.no_grad()
    def zero_offsets(self) -> None:
        """Sample exactly at the reference locations (tests)."""
        nn.init.zeros_(self.offsets.weight)
        nn.init.zeros_(self.offsets.bias)

    def forward(self, query: torch.Tensor, reference: torch.Tensor, valid: torch.Tensor | None,
                values: Sequence[torch.Tensor]) -> torch.Tensor:
        b, n, _ = query.shape
        h, L, Z, P = self.heads, self.levels, self.anchors, self.points
        if len(values) != L:
            raise ValueError(f"{len(values)} value maps for a sampler of {L} levels")
        if reference.dim() == 4:
            reference = reference.unsqueeze(2).expand(b, n, L, Z, 2)
        offsets = self.offsets(query).view(b, n, h, L, Z, P, 2)
        weights = self.weights(query).view(b, n, h, L * Z * P).softmax(-1).view(b, n, h, L, Z, P)
        if valid is not None:
            valid = valid if valid.dim() == 4 else valid.unsqueeze(2).expand(b, n, L, Z)
            weights = weights * valid[:, :, None, :, :, None].to(weights.dtype)
        out = query.new_zeros(b, h, self.dim // h, n)
        for lvl, value in enumerate(values):
            hl, wl = value.shape[-2:]
            v = self.value(value.flatten(2).transpose(1, 2)).transpose(1, 2)  # (B, C, H W)
            v = v.reshape(b * h, self.dim // h, hl, wl)
            scale = offsets.new_tensor([2.0 / wl, 2.0 / hl])
            loc = reference[:, :, None, lvl, :, None, :] + offsets[:, :, :, lvl] * scale  # (B, N, h, Z, P, 2)
            loc = loc.permute(0, 2, 1, 3, 4, 5).reshape(b * h, n, Z * P, 2)
            sampled = sample_bilinear(v, loc, self.tag).view(b, h, self.dim // h, n, Z * P)
            w = weights[:, :, :, lvl].permute(0, 2, 1, 3, 4).reshape(b, h, 1, n, Z * P)
            out = out + (sampled * w).sum(-1)
        return self.out(out.reshape(b, self.dim, n).transpose(1, 2))
