"""Training objectives.

``masked_bce`` is the paper's Eq. (occloss): binary cross-entropy over acoustically observed
cells only, normalised per frame by the number of observed cells, then averaged over the
frames of the batch. Unknown cells (weight 0) contribute neither loss nor gradient.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def masked_bce(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``(B, X, Y)`` logits, target in [0, 1], weight >= 0 -> scalar.

    Per frame ``sum(w * bce) / max(sum(w), 1)``; frames without any observed cell add 0.
    """
    bce = F.binary_cross_entropy_with_logits(logits.float(), target.float(), reduction="none")
    w = weight.float()
    per_frame = (w * bce).flatten(1).sum(1) / w.flatten(1).sum(1).clamp(min=1.0)
    return per_frame.mean()


def log_transmittance(polar_logits: torch.Tensor) -> torch.Tensor:
    """``(B, A, R)`` occupancy logits -> ``(B, A, R)`` log-probability that a ray along the
    azimuth reaches bin r unblocked: ``sum_{r' < r} log(1 - sigmoid(L[r']))`` (0 at r = 0)."""
    log_free = F.logsigmoid(-polar_logits.float())
    cumulative = torch.cumsum(log_free, dim=-1)
    return torch.cat([torch.zeros_like(cumulative[..., :1]), cumulative[..., :-1]], dim=-1)


def survival_loss(polar_logits: torch.Tensor, warp, weight: torch.Tensor) -> torch.Tensor:
    """Survival supervision of the polar variant: every acoustically observed cell (free or
    occupied) was reached by a sonar ray, so its transmittance should be 1.

    ``-log T`` is warped to Cartesian and averaged over observed cells (``weight``
    ``(B, X, Y)``), per frame like ``masked_bce``. Under first return this asks for no
    occupancy in front of any observed cell; projected 3-D returns violate that (free cells
    behind a return at another height), which is the paper's explanation of why it does not help.
    """
    neg_log_t = -warp(log_transmittance(polar_logits))
    w = weight.float()
    per_frame = (w * neg_log_t).flatten(1).sum(1) / w.flatten(1).sum(1).clamp(min=1.0)
    return per_frame.mean()
