"""Models for tests: random weights that make every layer matter."""

from __future__ import annotations

import torch


def randomised(model: torch.nn.Module, seed: int = 1) -> torch.nn.Module:
    """Every zero-initialised parameter drawn at random (the others keep their random init):
    a zero layer (GaussianFormer's refine head, sampling offsets) makes a fresh model ignore
    its inputs, and a test of what the output depends on would pass by construction."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for parameter in model.parameters():
            if not parameter.any():
                parameter.copy_(torch.randn(parameter.shape, generator=generator) * 0.1)
    return model.eval()
