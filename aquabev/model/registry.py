"""The variant registry: ``@register_variant(name, label)`` makes a builder available as
``model.variant``, ``build_model`` builds the one a config names.

The variants register themselves when their modules are imported; importing the package
``aquabev.model`` imports them all (AquaBEV and its ablations, the prior, the seven transferred
baselines). The hyper-parameters a variant owns are its table of ``aquabev.hparams``
(``cfg.params``), which loading a config reads without torch; registering a name that table
does not know is an error.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from uscenes_tools.config import GridConfig, PolarConfig
from uscenes_tools.errors import ConfigError

from .. import hparams
from ..config import ModelConfig
from ..config_checks import raise_problems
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
    hparams.section_of(name)  # the variant's table must exist before anything can configure it

    def wrap(build: Builder) -> Builder:
        VARIANTS[name] = Variant(name, label, build)
        return build

    return wrap


def build_model(cfg: ModelConfig, grid: GridConfig, polar: PolarConfig, image_size: tuple[int, int]) -> BevModel:
    """Build ``cfg.variant`` for the shard geometry ``grid`` / ``polar`` and input ``(H, W)``.

    ``cfg`` passes the same checks as a loaded config's ``[model]`` first (a ``ModelConfig``
    built in Python has not been through ``load_config``)."""
    raise_problems(cfg.sections())
    variant = VARIANTS.get(cfg.variant)
    if variant is None:
        raise ConfigError(f"model.variant: unknown {cfg.variant!r}; registered: {', '.join(sorted(VARIANTS))}")
    return variant.build(cfg, grid, polar, image_size)
