"""The per-cell prior (``model.variant = "prior"``): the training set's occupancy frequency of
every cell, whatever the image. A sanity baseline: a model that does not beat it has learned
nothing from the image."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from uscenes_tools.config import GridConfig, PolarConfig

from ..geometry import CameraGeometry
from .interface import BevModel, BevOutput
from .registry import register_variant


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


@register_variant("prior", "Prior (per-cell frequency)")
def _build_prior(cfg, grid, polar, image_size):
    return PriorModel(grid, polar)
