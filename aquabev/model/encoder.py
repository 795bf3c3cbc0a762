"""Image encoder: a timm backbone whose feature maps become C-dimensional image tokens.

Pretrained weights never come from the network unless asked for: ``pretrained="none"`` is a
random init, a path loads a local checkpoint file through timm's ``pretrained_cfg_overlay``,
``"package:NAME"`` loads weights that a pip package ships (``aquabev.model.pretrained``: no
download), ``"hub"`` downloads through timm and fails with a clear message when the machine is
offline.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import timm
import torch
from torch import nn

from uscenes_tools.errors import ConfigError

from ..config import ModelConfig
from ..config_checks import INPUT_NORMS
from .posenc import sincos_2d
from .pretrained import INPUT_SCALING, packaged_backbone, parse_package_source

log = logging.getLogger(__name__)

IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
LUMA = (0.299, 0.587, 0.114)  # Rec. 601 luminance weights (the "luminance" input, the gate's contrast)


def backbone_scaling(timm_name: str, backbone: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel (mean, std) in pixel units that the backbone's weights expect: the TF ports'
    (pixel - 127) / 128 where ``INPUT_SCALING`` names the architecture, else timm's
    ``pretrained_cfg`` (ImageNet mean and std by default)."""
    if timm_name in INPUT_SCALING:
        mean, std = INPUT_SCALING[timm_name]
        return torch.full((3,), mean), torch.full((3,), std)
    cfg = getattr(backbone, "pretrained_cfg", None) or {}
    return torch.tensor(cfg.get("mean", IMAGENET_MEAN)) * 255.0, torch.tensor(cfg.get("std", IMAGENET_STD)) * 255.0


def create_backbone(timm_name: str, pretrained: str, image_size: tuple[int, int],
                    levels: tuple[int, ...] = (-1,)) -> nn.Module:
    """A timm feature-pyramid model returning pyramid ``levels`` with the requested weights.

    No parameter may go unused (DDP requires that): timm prunes the stages after the deepest
    requested level for most backbones, ``prune_unused_stages`` does it for the rest.
    """
    return prune_unused_stages(_backbone(timm_name, pretrained, image_size, levels))


def _backbone(timm_name: str, pretrained: str, image_size: tuple[int, int], levels: tuple[int, ...]) -> nn.Module:
    kwargs: dict = {"features_only": True, "out_indices": tuple(sorted(set(levels), key=levels.index))}
    if "vit" in timm_name or "dinov2" in timm_name:
        # ViTs have a fixed token grid unless told otherwise; pad to the patch size.
        kwargs.update(img_size=image_size, dynamic_img_size=True, dynamic_img_pad=True)
    if pretrained == "none":
        return _create(timm_name, False, kwargs)
    package = parse_package_source(pretrained)
    if package is not None:
        return packaged_backbone(package, timm_name, kwargs)
    if pretrained == "hub":
        try:
            return _create(timm_name, True, kwargs)
        except OSError as exc:
            raise ConfigError(
                f"model.pretrained='hub': could not fetch weights of {timm_name} ({exc.__class__.__name__}); "
                "the machine may be offline: pass a local file (--pretrained PATH) or 'none'"
            ) from exc
    path = Path(pretrained)
    if not path.is_file():
        raise ConfigError(f"model.pretrained: {path} is not a file (expected 'none', 'hub', "
                          "'package:NAME' or a checkpoint path)")
    return _create(timm_name, True, {**kwargs, "pretrained_cfg_overlay": {"file": str(path)}})


def prune_unused_stages(backbone: nn.Module) -> nn.Module:
    """Drop the blocks after the deepest requested level of timm's ``EfficientNetFeatures``,
    which keeps and runs them (measured: ``blocks.5`` and ``.6`` of EfficientNet-Lite0 got no
    gradient for levels at stride 8 and 16). Other backbones are returned as they are."""
    stage_out = getattr(backbone, "_stage_out_idx", None)
    blocks = getattr(backbone, "blocks", None)
    if isinstance(stage_out, dict) and isinstance(blocks, nn.Sequential) and stage_out:
        backbone.blocks = blocks[: max(stage_out)]  # forward taps block i for stage i + 1
    return backbone


def _create(timm_name: str, pretrained: bool, kwargs: dict) -> nn.Module:
    try:
        return timm.create_model(timm_name, pretrained=pretrained, **kwargs)
    except RuntimeError as exc:
        if "Unknown model" in str(exc):
            raise ConfigError(f"model.encoder: timm has no model {timm_name!r}") from exc
        raise
    except IndexError as exc:
        raise ConfigError(f"model.feature_levels {kwargs['out_indices']}: {timm_name} has no such "
                          "pyramid level") from exc


def retinex(images: torch.Tensor, sigma_fraction: float = 0.125) -> torch.Tensor:
    """Single-scale retinex: ``log(1 + I) - blur(log(1 + I))`` per channel, ``(B, 3, H, W)``.

    Image = reflectance x illumination; in the log domain a wide Gaussian blur estimates the
    illumination (lamp hotspot, vignetting, the veil's smooth gradient) and subtracting it
    keeps the reflectance edges the geometry is read from. The blur's sigma is
    ``sigma_fraction`` of the shorter image side, so the result does not depend on resolution.
    """
    from torchvision.transforms.functional import gaussian_blur

    log = torch.log1p(images.float())
    side = min(images.shape[-2:])
    sigma = max(sigma_fraction * side, 0.5)
    radius = min(math.ceil(3 * sigma), (side - 1) // 2)  # reflect padding must stay inside
    return log - gaussian_blur(log, [2 * radius + 1] * 2, [sigma, sigma])


class ImageEncoder(nn.Module):
    """RGB ``(B, 3, H, W)`` float in [0, 255] -> image tokens ``(B, N_img, C)``.

    Each selected pyramid level is projected to C channels by a 1x1 convolution, flattened and
    given a fixed 2-D sinusoidal position (normalised image coordinates) plus a learned level
    embedding: the cross-attention needs to know where in the image a token comes from,
    because no camera geometry is given to the model.
    """

    def __init__(self, timm_name: str, embed_dim: int, feature_levels: tuple[int, ...],
                 image_size: tuple[int, int], pretrained: str = "none", input_norm: str = "dataset") -> None:
        super().__init__()
        if input_norm not in INPUT_NORMS:
            raise ConfigError(f"model.input_norm: {input_norm!r}, expected one of {', '.join(INPUT_NORMS)}")
        self.input_norm = input_norm
        self.backbone = create_backbone(timm_name, pretrained, image_size, feature_levels)
        channels = self.backbone.feature_info.channels()
        # 1x1 projection + GroupNorm, as Deformable DETR's input projection: the projected
        # features must be on the scale of the position encoding added next. Without the norm
        # a randomly initialised backbone's projected features were so small next to the
        # position that the tokens varied between images by 3 % of their spread (measured), and
        # every query read the same tokens whatever the image.
        groups = math.gcd(32, embed_dim)
        self.proj = nn.ModuleList(nn.Sequential(nn.Conv2d(c, embed_dim, 1), nn.GroupNorm(groups, embed_dim))
                                  for c in channels)
        self.level_embed = nn.Parameter(torch.zeros(len(channels), embed_dim))
        self.norm = nn.LayerNorm(embed_dim)
        self.embed_dim = embed_dim
        mean, std = backbone_scaling(timm_name, self.backbone)
        self.register_buffer("pixel_mean", mean.view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", std.view(1, 3, 1, 1), persistent=False)
        # Where a natural (ImageNet) image lands in the backbone's input space, per channel:
        # the per-image modes normalise into this range, so a backbone whose weights expect
        # (pixel - 127) / 128 gets inputs of the spread it was trained on. For ImageNet-
        # normalised backbones it is exactly mean 0, std 1 (the per-image modes unchanged).
        imagenet_mean, imagenet_std = torch.tensor(IMAGENET_MEAN) * 255.0, torch.tensor(IMAGENET_STD) * 255.0
        self.register_buffer("range_mean", ((imagenet_mean - mean) / std).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("range_std", (imagenet_std / std).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("luma", torch.tensor(LUMA).view(1, 3, 1, 1), persistent=False)

    @classmethod
    def from_config(cls, cfg: ModelConfig, image_size: tuple[int, int]) -> ImageEncoder:
        """The encoder of a variant: the same one, from the shared ``[model]`` keys, for all."""
        return cls(cfg.timm_name, cfg.embed_dim, cfg.feature_levels, image_size, cfg.pretrained, cfg.input_norm)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.tokens_and_columns(images)[0]

    def tokens_and_columns(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Image tokens ``(B, N, C)`` and the normalised column (0 left edge, 1 right edge) of
        every token ``(N,)``, for attention biases that depend on where a token lies."""
        features = self.backbone(self.normalise(images))
        tokens, columns = zip(*(self._tokens(k, feature) for k, feature in enumerate(features)), strict=True)
        return self.norm(torch.cat(tokens, dim=1)), torch.cat(columns)

    def normalise(self, images: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` in [0, 255] -> the backbone's input.

        "dataset": the backbone's mean and std (ImageNet's, or the TF ports' 127 and 128).
        The other modes normalise per image and then map mean 0 / std 1 to where an ImageNet
        image lies in the backbone's input space (``range_mean`` / ``range_std``: exactly 0 / 1
        for ImageNet-normalised backbones). "per_image": every image's own
        per-channel mean and std (grey-world colour constancy): removes the colour cast and
        brightness of the water, which differ from dive to dive and are the first shortcut a
        model trained from scratch takes. "retinex": ``retinex`` first, then per image.
        "luminance": the image's luminance only, normalised by its own mean and std and given
        to all three input channels. Water colours a scene by wavelength-dependent attenuation,
        the most dive-specific thing in an underwater image; geometry is in the luminance. (In
        olive water the blue channel holds almost nothing, and per-channel normalisation
        blows its noise up into purple corners that no clear-water image has.)
        """
        x = images.float()
        if self.input_norm == "dataset":
            return (x - self.pixel_mean) / self.pixel_std
        if self.input_norm == "retinex":
            x = retinex(x)
        elif self.input_norm == "luminance":
            x = (x * self.luma.to(x.dtype)).sum(dim=1, keepdim=True)
        mean = x.mean(dim=(2, 3), keepdim=True)
        std = x.std(dim=(2, 3), keepdim=True).clamp(min=1e-3 if self.input_norm == "retinex" else 1.0)
        z = (x - mean) / std
        if self.input_norm == "luminance":  # one grey image in all three channels
            return z.expand(-1, 3, -1, -1) * self.range_std.mean() + self.range_mean.mean()
        return z * self.range_std + self.range_mean

    def _tokens(self, k: int, feature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One level ``(B, c, h, w)`` -> tokens ``(B, h * w, C)`` with position and level
        embedding, and each token's normalised column ``(h * w,)`` (row-major)."""
        f = self.proj[k](feature)
        h, w = f.shape[-2:]
        rows = (torch.arange(h, device=f.device) + 0.5) / h
        cols = (torch.arange(w, device=f.device) + 0.5) / w
        pos = sincos_2d(rows, cols, self.embed_dim, scale=1.0 / torch.pi).to(f.dtype)
        return f.flatten(2).transpose(1, 2) + pos + self.level_embed[k].to(f.dtype), cols.repeat(h)

