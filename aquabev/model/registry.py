"""The variant registry: ``@register_variant(name, label)`` makes a builder available as
``model.variant``, ``build_model`` builds the one a config names.

The variants register themselves when their modules are imported; importing the package
``aquabev.model`` imports them all (AquaBEV and its ablations, the prior, the seven transferred
baselines).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from uscenes_tools.config import GridConfig, PolarConfig
from uscenes_tools.errors import ConfigError

from ..config import ModelConfig
from .interface import BevModel

Builder = Callable[[ModelConfig, GridConfig, PolarConfig, tuple[int, int]], BevModel]


@dataclass(frozen=True)
class Variant:
    name: str
    label: str  # row label of the result tables
    build: Builder


VARIANTS: dict[str, Variant] = {}


def register_variant(name: str, label: str) -> Callable[[Builder], Builder]:
    """Decorator: make ``build(cfg, grid, polar, image_size)`` available as ``model.variant``."""

    def wrap(build: Builder) -> Builder:
        VARIANTS[name] = Variant(name, label, build)
        return build

    return wrap


def build_model(cfg: ModelConfig, grid: GridConfig, polar: PolarConfig, image_size: tuple[int, int]) -> BevModel:
    """Build ``cfg.variant`` for the shard geometry ``grid`` / ``polar`` and input ``(H, W)``."""
    variant = VARIANTS.get(cfg.variant)
    if variant is None:
        raise ConfigError(f"model.variant: unknown {cfg.variant!r}; registered: {', '.join(sorted(VARIANTS))}")
    return variant.build(cfg, grid, polar, image_size)
