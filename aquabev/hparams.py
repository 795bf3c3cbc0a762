"""The hyper-parameters each variant owns: the ``[model.<section>]`` tables of a config.

``[model]`` holds what every network shares (the encoder, its width C, heads, layers);
everything else belongs to one variant, or to the family of variants that share one network:

| table | variants |
|---|---|
| ``[model.aquabev]`` | ``aquabev`` and its Table 2 ablations (``polar``, ``cartesian``, ``polar_survival``, ``polar_metric_angular``, ``polar_full_context``) |
| ``[model.prior]`` | ``prior`` |
| ``[model.<name>]`` | each transferred baseline of Table 1 (``surroundocc``, ``bevformer``, ``voxformer``, ``monoscene``, ``tpvformer``, ``occformer``, ``gaussianformer``) |

A table is one frozen dataclass here. The baselines' tables are assembled from a few shared
groups of fields (``Volume``, ``LiftSplatDepth``, ...), so a field that several methods read
has one default and one comment. This module imports no torch: loading a config must not need
the model stack. ``aquabev.model.registry`` refuses to register a variant that
``VARIANT_SECTIONS`` does not name.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from uscenes_tools.errors import ConfigError


@dataclass(frozen=True, kw_only=True)
class AquaBEVParams:
    """``[model.aquabev]``: polar (or Cartesian) queries, a decoder, the warp to the BEV grid."""

    num_azimuth: int = 96  # polar query grid over the shard's sector: azimuth bins ...
    num_range: int = 96  # ... and range bins
    decoder_kernel: int = 3
    dilations: tuple[int, ...] = (1, 2, 4, 8)
    cartesian_stride: int = 2  # Cartesian decoder: one query per stride x stride BEV cells
    survival_weight: float = 0.1  # weight of the survival term (polar_survival only)
    metric_length_scale_m: float = 0.3  # initial coupling length (polar_metric_angular only)
    # Polar variants: a learned bias per Cartesian cell added after the warp. With
    # train.init_from_prior it starts at the prior's logits exactly (a polar bias can only hold
    # the prior resampled to the coarser polar grid), so the network learns a residual on it.
    cartesian_cell_bias: bool = False
    # Polar variants: learned attention logits that start each azimuth's queries on the image
    # columns of that azimuth (``aquabev.model.polar.AzimuthAttentionPrior``).
    azimuth_attention_prior: bool = False
    # Polar variants, an option beyond the paper: a learned per-cell gate g in (0, 1) between the
    # image logits and the training prior's logits, logits = prior + g (image - prior), predicted
    # per polar cell from the decoder's features (so from the image) and returned in
    # ``BevOutput.aux["gate"]``. Where the image says nothing the model can answer the prior.
    # Needs train.init_from_prior (the prior it falls back to).
    prior_gate: bool = False
    # The gate's logit is ``prior_gate_gain`` x its head, with its parameters divided as much: under
    # Adam they then move the logit that many times as far per step (``aquabev.model.gate``; at 1
    # the gate stayed at its start in 500 steps).
    prior_gate_gain: float = 1.0
    # With N > 0 the gate also reads the raw image's contrast in N bands of rows plus the whole
    # image, measured before the encoder's per-image normalisation removes it (0: not).
    prior_gate_visibility_bands: int = 0


@dataclass(frozen=True, kw_only=True)
class PriorParams:
    """``[model.prior]``: the per-cell training-set occupancy frequency."""

    threshold: float = 0.5  # the frequency that maps to probability 0.5
    fit_threshold: bool = False  # choose the threshold on the training targets instead


# The transferred baselines of Table 1 (``aquabev.model.baselines``). Their volumes span
# height_bins bins over z in [z_min_m, z_max_m] of the reference frame (never supervised: the
# targets are 2-D) at 1 / bev_stride of the target grid, collapsed to BEV by a max over z.


@dataclass(frozen=True, kw_only=True)
class HeightRange:
    z_min_m: float = -3.0
    z_max_m: float = 3.0


@dataclass(frozen=True, kw_only=True)
class Volume(HeightRange):
    bev_stride: int = 2
    height_bins: int = 8


@dataclass(frozen=True, kw_only=True)
class Deformable:
    num_points: int = 4  # deformable sampling points per head, level and reference point


@dataclass(frozen=True, kw_only=True)
class LiftSplatDepth:
    depth_bins: int = 48  # lift-splat: depth bins uniform over [depth_min_m, depth_max_m] of camera depth
    depth_min_m: float = 0.5
    depth_max_m: float = 12.0


@dataclass(frozen=True, kw_only=True)
class AuxLoss:
    aux_weight: float = 1.0  # weight of the method's own auxiliary losses


@dataclass(frozen=True, kw_only=True)
class SurroundOccParams(Volume, Deformable, AuxLoss):
    num_scales: int = 3  # volumes at bev_stride * 2^k, k < num_scales


@dataclass(frozen=True, kw_only=True)
class BEVFormerParams(Volume, Deformable):
    pass


@dataclass(frozen=True, kw_only=True)
class VoxFormerParams(Volume, Deformable, LiftSplatDepth, AuxLoss):
    num_proposals: int = 512  # voxels proposed by stage 1 per frame (fixed count)


@dataclass(frozen=True, kw_only=True)
class MonoSceneParams(Volume, AuxLoss):
    pass


@dataclass(frozen=True, kw_only=True)
class TPVFormerParams(Volume, Deformable):
    pass


@dataclass(frozen=True, kw_only=True)
class OccFormerParams(Volume, LiftSplatDepth):
    window: int = 5  # window of the per-slice attention (cells)


@dataclass(frozen=True, kw_only=True)
class GaussianFormerParams(HeightRange):
    num_gaussians: int = 512
    splat_radius: int = 6  # each Gaussian is splatted into a (2r + 1)^2 window


SECTIONS: dict[str, type] = {  # table name -> its dataclass
    "aquabev": AquaBEVParams,
    "prior": PriorParams,
    "surroundocc": SurroundOccParams,
    "bevformer": BEVFormerParams,
    "voxformer": VoxFormerParams,
    "monoscene": MonoSceneParams,
    "tpvformer": TPVFormerParams,
    "occformer": OccFormerParams,
    "gaussianformer": GaussianFormerParams,
}

AQUABEV_FAMILY = ("aquabev", "polar", "cartesian", "polar_survival", "polar_metric_angular", "polar_full_context")
VARIANT_SECTIONS: dict[str, str] = {  # model.variant -> the table it reads
    **{variant: "aquabev" for variant in AQUABEV_FAMILY},
    **{name: name for name in SECTIONS if name != "aquabev"},
}

# The flat [model] table of checkpoint version 2 held every table's fields under these names
# where they differ (``aquabev.checkpoint`` maps old checkpoints with it).
FLAT_NAMES: dict[tuple[str, str], str] = {
    ("prior", "threshold"): "prior_threshold",
    ("prior", "fit_threshold"): "prior_fit_threshold",
}


def section_of(variant: str) -> str:
    """The table that ``variant`` reads (``ConfigError`` naming the registered ones if none)."""
    if variant not in VARIANT_SECTIONS:
        raise ConfigError(f"model.variant: unknown {variant!r}; registered: {', '.join(sorted(VARIANT_SECTIONS))}")
    return VARIANT_SECTIONS[variant]


def flat_name(section: str, field: str) -> str:
    """The name a table's field had in the flat [model] table of checkpoint version 2."""
    return FLAT_NAMES.get((section, field), field)


def moved_to(flat_key: str) -> list[str]:
    """Where a key of the old flat [model] table lives now (dotted, e.g. ``model.voxformer.num_proposals``)."""
    return [f"model.{section}.{f.name}" for section, cls in SECTIONS.items() for f in dataclasses.fields(cls)
            if flat_name(section, f.name) == flat_key]
