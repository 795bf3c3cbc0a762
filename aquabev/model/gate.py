"""The fallback to the prior (``model.aquabev.prior_gate``, an option beyond the paper).

A per-cell gate ``g`` in (0, 1) mixes the image's logits with the training prior's:
``logits = prior + g (image - prior)``. Where the image says nothing the model can answer what
the prior answers. Two things decide whether such a gate learns at all in a short CPU training:

- **Its gain.** Under Adam every parameter moves by about the learning rate per step whatever
  its gradient, so in 500 steps at 3e-4 a gate logit started at 2 can move by 0.15: the gate
  stays at its start (measured: 0.87-0.89 everywhere). ``gain`` scales the gate's logit and
  divides its parameters by as much, which leaves the untrained gate unchanged and lets each
  step move the logit ``gain`` times as far.
- **What it sees.** The encoder normalises every image by its own mean and std, which removes
  exactly what tells a blind frame from a clear one: its contrast. ``band_contrast`` measures
  the raw image's contrast per band of rows (the far range lies near the horizon, the near
  range at the bottom) before that normalisation, and the gate learns one weight per band and
  range bin on it (started at zero, so it adds nothing until it is learned).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .decoders import OccupancyHead
from .encoder import LUMA

# Contrast is measured at a quarter of the input size, so that pixel noise and marine snow
# (which raise a frame's standard deviation without showing anything) count for little.
CONTRAST_POOL = 4
# The reference the log contrast is measured from: about a clear training dive's (0.16-0.32).
REFERENCE_CONTRAST = 0.2


def band_contrast(images: torch.Tensor, bands: int) -> torch.Tensor:
    """``(B, 3, H, W)`` in [0, 255] -> ``(B, bands + 1)``: the log RMS contrast (std / mean of
    the luminance at 1/4 size) of each of ``bands`` horizontal bands, top first, and of the whole
    image, relative to ``REFERENCE_CONTRAST``."""
    weights = torch.tensor(LUMA, dtype=torch.float32, device=images.device).view(1, 3, 1, 1)
    luma = (images.float() * weights).sum(dim=1, keepdim=True)
    pool = max(1, min(CONTRAST_POOL, luma.shape[-2] // bands))
    small = F.avg_pool2d(luma, pool)[:, 0]  # (B, h, w)
    parts = [*torch.tensor_split(small, bands, dim=1), small]

    def contrast(part: torch.Tensor) -> torch.Tensor:
        flat = part.flatten(1)
        return flat.std(dim=1) / flat.mean(dim=1).clamp(min=1.0)

    c = torch.stack([contrast(p) for p in parts], dim=1)
    return torch.log(c.clamp(min=1e-3)) - math.log(REFERENCE_CONTRAST)


class GateHead(OccupancyHead):
    """Per polar cell, the logit of the gate ``(B, C, A, R) -> (B, A, R)``: the occupancy head's
    shape (a 1x1 head on the decoder's features plus a learned bias per cell), times ``gain``,
    plus with ``visibility_bands`` a learned weight per contrast band and range bin.

    It starts at ``initial_logit`` (gate 0.88: the image's answer, mostly) with small weights,
    so an untrained gated model is the ungated one, scaled a little towards the prior."""

    def __init__(self, dim: int, shape: tuple[int, int], initial_logit: float = 2.0, gain: float = 1.0,
                 visibility_bands: int = 0) -> None:
        super().__init__(dim, shape, initial_logit)
        self.gain = float(gain)
        self.visibility_bands = visibility_bands
        with torch.no_grad():
            self.logit.weight.mul_(0.1 / self.gain)
            self.logit.bias.div_(self.gain)
        self.visibility_weight = (nn.Parameter(torch.zeros(visibility_bands + 1, shape[1]))
                                  if visibility_bands else None)

    def forward(self, h: torch.Tensor, images: torch.Tensor | None = None) -> torch.Tensor:
        raw = super().forward(h)
        if self.visibility_weight is not None:
            if images is None:
                raise ValueError("this gate reads the image's contrast: pass the images")
            raw = raw + (band_contrast(images, self.visibility_bands) @ self.visibility_weight)[:, None, :]
        return self.gain * raw
