"""The interface of every variant: ``BevModel`` and its ``BevOutput``.

``forward(images, geometry)`` maps RGB ``(B, 3, H, W)`` float in [0, 255] and the batch's
``CameraGeometry`` (intrinsics at the input size and the camera pose in the BEV frame,
``aquabev.geometry``) to a ``BevOutput`` with Cartesian logits ``(B, X, Y)``; calibration-free
variants ignore the geometry, projection-based ones (``uses_geometry``) require it.
``loss(output, target, weight)`` returns the training objective: the masked BCE of the logits
plus the method's own terms (``auxiliary_losses``); ``valid`` ``(X, Y)`` bool marks the cells
inside the polar sector (the only cells that enter loss and metrics). Training, evaluation and
the benchmark only use this interface, so a new method is one ``BevModel`` subclass plus one
``@register_variant`` builder (``aquabev.model.registry``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from uscenes_tools.config import GridConfig, PolarConfig
from uscenes_tools.errors import ConfigError

from ..geometry import CameraGeometry
from ..losses import masked_bce
from .warp import sector_mask


@dataclass
class BevOutput:
    logits: torch.Tensor  # (B, X, Y) Cartesian logits
    polar_logits: torch.Tensor | None = None  # (B, A, R) for polar variants
    aux: dict[str, torch.Tensor] | None = None  # a method's intermediate outputs for its own losses


class BevModel(nn.Module):
    """Interface of every variant. Subclasses implement ``forward`` and, where the method has
    terms of its own, ``auxiliary_losses``."""

    trainable = True
    uses_geometry = False  # projection-based variants: forward needs the batch geometry

    def __init__(self, grid: GridConfig, polar: PolarConfig) -> None:
        super().__init__()
        self.grid_spec, self.polar_spec = grid, polar
        self.register_buffer("valid", sector_mask(grid, polar), persistent=False)

    def loss(self, output: BevOutput, target: torch.Tensor, weight: torch.Tensor) -> dict[str, torch.Tensor]:
        """``target`` ``(B, X, Y)`` occupancy in [0, 1], ``weight`` ``(B, X, Y)`` observation
        weight (the mask M, soft under MixUp) -> ``{"loss": total, "occ": masked BCE, one entry
        per auxiliary term}`` (the parts detached, for logging)."""
        weight = weight * self.valid
        occ = masked_bce(output.logits, target, weight)
        total, parts = occ, {"occ": occ.detach()}
        for name, (factor, term) in self.auxiliary_losses(output, target, weight).items():
            total = total + factor * term
            parts[name] = term.detach()
        return {"loss": total, **parts}

    def auxiliary_losses(self, output: BevOutput, target: torch.Tensor, weight: torch.Tensor
                         ) -> dict[str, tuple[float, torch.Tensor]]:
        """The method's own terms ``name -> (factor, value)``, added to the masked BCE as
        ``factor * value``; ``weight`` is already restricted to ``valid``. None by default."""
        return {}

    def init_from_prior(self, frequency: torch.Tensor) -> None:
        """Start the per-cell output bias at the training set's occupancy frequency ``(X, Y)``
        (``train.init_from_prior``); variants without one ignore it."""

    def require_geometry(self, geometry: CameraGeometry | None, images: torch.Tensor) -> CameraGeometry:
        """The geometry of a projection-based variant's batch, checked."""
        if geometry is None:
            raise ConfigError(f"{type(self).__name__} projects BEV cells into the image and needs the camera "
                              "geometry (K and T_ref_camera) of every frame")
        # Shapes, not len(): int() would fix the batch size in an exported graph.
        if geometry.K.shape[0] != images.shape[0]:
            raise ValueError(f"geometry of {geometry.K.shape[0]} frames for a batch of {images.shape[0]}")
        return geometry
