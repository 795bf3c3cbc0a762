"""Packaged pretrained weights (``model.pretrained = "package:NAME"``): the name mapping is right
(the loaded classifier recognises two photographs), a wrong file is refused naming the first
differing tensor, a missing package names the pip extra, and the encoder's feature pyramid
carries the very weights that were checked on the full model."""

from __future__ import annotations

import dataclasses
import importlib.metadata
from pathlib import Path

import cv2
import pytest
import torch

from aquabev.config import load_config
from aquabev.model.encoder import ImageEncoder, create_backbone
from aquabev.model.pretrained import (
    WEIGHT_PACKAGES,
    load_full_model,
    locate_weights,
    map_state_dict,
    parse_package_source,
    published_params_m,
    read_state_dict,
)
from uscenes_tools.errors import ConfigError

PHOTOS = Path(__file__).resolve().parents[1] / "data" / "photos"
# ImageNet-1k class indices: 281-285 are the domestic cats (285 Egyptian cat), 967 espresso.
EXPECTED = {"chelsea_224.jpg": 285, "coffee_224.jpg": 967}


def _installed(name: str) -> bool:
    try:
        importlib.metadata.distribution(WEIGHT_PACKAGES[name].distribution)
    except importlib.metadata.PackageNotFoundError:
        return False
    return True


def needs(name: str):
    return pytest.mark.skipif(not _installed(name), reason=f"{WEIGHT_PACKAGES[name].distribution} is not "
                              "installed (the [pretrained] extra; .ci/run installs it)")


def _photo(name: str) -> torch.Tensor:
    rgb = cv2.cvtColor(cv2.imread(str(PHOTOS / name)), cv2.COLOR_BGR2RGB)
    return torch.from_numpy(rgb).permute(2, 0, 1).float()[None]


@pytest.mark.parametrize("name", sorted(WEIGHT_PACKAGES))
def test_packaged_weights_classify_the_photographs(name: str) -> None:
    """The mapping is right only if the classifier works: top-1 is the photograph's class,
    confidently, at the TF ports' input scaling (pixel - 127) / 128."""
    if not _installed(name):
        pytest.skip(f"{WEIGHT_PACKAGES[name].distribution} is not installed (the [pretrained] extra)")
    model = load_full_model(WEIGHT_PACKAGES[name])
    for photo, cls in EXPECTED.items():
        with torch.inference_mode():
            probs = model((_photo(photo) - 127.0) / 128.0).softmax(-1)[0]
        assert int(probs.argmax()) == cls, (photo, probs.topk(3))
        assert float(probs[cls]) > 0.5, (photo, float(probs[cls]))


@needs("efficientnet_lite0")
def test_a_shape_or_count_mismatch_names_the_first_differing_tensor() -> None:
    source = read_state_dict(locate_weights(WEIGHT_PACKAGES["efficientnet_lite0"]))
    import timm

    target = timm.create_model("tf_efficientnet_lite0", pretrained=False).state_dict()
    assert len(map_state_dict(source, target, "lite0")) == len(target) == 296
    wrong = dict(source)
    wrong["_blocks.3._project_conv.weight"] = torch.zeros(1, 2, 1, 1)
    with pytest.raises(ConfigError, match=r"_blocks\.3\._project_conv\.weight .* blocks\.2\.0\.conv_pwl\.weight"):
        map_state_dict(wrong, target, "lite0")
    short = dict(list(source.items())[:-2])  # the classifier's weight and bias missing
    with pytest.raises(ConfigError, match=r"294 tensors for a network of 296 .*classifier\.weight"):
        map_state_dict(short, target, "lite0")
    lite1 = timm.create_model("tf_efficientnet_lite1", pretrained=False).state_dict()
    with pytest.raises(ConfigError, match="first differing tensor|tensors for a network"):
        map_state_dict(source, lite1, "lite0 -> lite1")


@needs("efficientnet_lite0")
def test_a_tensor_of_another_role_is_refused_even_with_the_same_shape() -> None:
    """bn weight and bias have one shape: swapping two entries must still fail by role."""
    source = read_state_dict(locate_weights(WEIGHT_PACKAGES["efficientnet_lite0"]))
    keys = list(source)
    swapped = {**{k: source[k] for k in keys[:1]}, keys[2]: source[keys[2]], keys[1]: source[keys[1]],
               **{k: source[k] for k in keys[3:]}}
    import timm

    target = timm.create_model("tf_efficientnet_lite0", pretrained=False).state_dict()
    with pytest.raises(ConfigError, match=r"_bn0\.bias .* bn1\.weight"):
        map_state_dict(swapped, target, "lite0")


def test_a_missing_package_names_the_pip_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    absent = dataclasses.replace(WEIGHT_PACKAGES["efficientnet_lite0"], distribution="no-such-weights-package")
    with pytest.raises(ConfigError, match=r"no-such-weights-package, which is not installed: .*\[pretrained\]"):
        locate_weights(absent)
    monkeypatch.setitem(WEIGHT_PACKAGES, "efficientnet_lite0", absent)
    with pytest.raises(ConfigError, match=r"\[pretrained\]"):
        create_backbone("tf_efficientnet_lite0", "package:efficientnet_lite0", (64, 112), (-3, -2))


def test_unknown_package_names_and_the_wrong_encoder_are_refused() -> None:
    with pytest.raises(ConfigError, match="known: package:efficientnet_lite0"):
        parse_package_source("package:resnet50")
    assert parse_package_source("none") is None


@needs("efficientnet_lite0")
def test_the_wrong_encoder_for_the_packaged_weights_is_refused() -> None:
    with pytest.raises(ConfigError, match="holds weights of tf_efficientnet_lite0; model.encoder is 'resnet18'"):
        create_backbone("resnet18", "package:efficientnet_lite0", (64, 112), (-3, -2))


@needs("efficientnet_lite0")
def test_a_damaged_file_is_refused_by_its_checksum(tmp_path: Path) -> None:
    path = tmp_path / "w.pth"
    torch.save({"a": torch.zeros(1)}, path)
    with pytest.raises(ConfigError, match="SHA-256"):
        read_state_dict(path, WEIGHT_PACKAGES["efficientnet_lite0"].sha256)


@needs("efficientnet_lite0")
def test_the_feature_pyramid_carries_the_checked_weights_and_drops_unused_stages() -> None:
    """Stride 8 and 16 of the encoder are the full (checked) model's activations after the
    same blocks, and no parameter of the pyramid goes without gradient (DDP needs that)."""
    full = load_full_model(WEIGHT_PACKAGES["efficientnet_lite0"])
    pyramid = create_backbone("tf_efficientnet_lite0", "package:efficientnet_lite0", (64, 112), (-3, -2)).eval()
    x = (torch.rand(1, 3, 64, 112) * 255 - 127) / 128
    with torch.no_grad():
        h = full.bn1(full.conv_stem(x))
        taps = []
        for k, block in enumerate(full.blocks[:5]):
            h = block(h)
            if k in (2, 4):
                taps.append(h)
        got = pyramid(x)
    assert [t.shape[1] for t in got] == [40, 112]
    for a, b in zip(got, taps, strict=True):
        torch.testing.assert_close(a, b)
    pyramid.train()
    sum(t.sum() for t in pyramid(x)).backward()
    assert [n for n, p in pyramid.named_parameters() if p.grad is None] == []


def test_tf_port_scaling_and_the_per_image_range() -> None:
    """(pixel - 127) / 128 in "dataset" mode; the per-image modes land where an ImageNet image
    lies in that space; for an ImageNet-normalised backbone they stay mean 0 / std 1."""
    enc = ImageEncoder("tf_efficientnet_lite0", 16, (-3, -2), (64, 112), "none", "dataset")
    x = torch.rand(2, 3, 64, 112) * 255
    torch.testing.assert_close(enc.normalise(x), (x - 127) / 128)
    enc.input_norm = "per_image"
    z = enc.normalise(x)
    torch.testing.assert_close(z.mean(dim=(2, 3)), enc.range_mean.flatten().expand(2, 3), atol=1e-4, rtol=0)
    assert enc.range_std.flatten().tolist() == pytest.approx([0.229 * 255 / 128, 0.224 * 255 / 128,
                                                              0.225 * 255 / 128])
    resnet = ImageEncoder("resnet10t", 16, (-2, -1), (64, 112), "none", "luminance")
    assert resnet.range_mean.abs().max() == 0 and (resnet.range_std == 1).all()


def test_published_parameter_count_of_lite0() -> None:
    """EfficientNet-Lite0 is published as 4.7 M parameters; timm's full model has 4,652,008."""
    assert round(published_params_m("tf_efficientnet_lite0"), 1) == WEIGHT_PACKAGES["efficientnet_lite0"].published_params_m


@needs("efficientnet_lite0")
def test_tiny_pretrained_builds_with_the_packaged_weights() -> None:
    from aquabev.model.registry import build_model
    from uscenes_tools.config import GridConfig, PolarConfig

    cfg = load_config("tiny_pretrained")
    assert cfg.model.pretrained == "package:efficientnet_lite0"
    model = build_model(cfg.model, GridConfig(), PolarConfig(), cfg.data.image_size)
    full = load_full_model(WEIGHT_PACKAGES["efficientnet_lite0"]).state_dict()
    torch.testing.assert_close(model.encoder.backbone.state_dict()["blocks.4.2.conv_pwl.weight"],
                               full["blocks.4.2.conv_pwl.weight"])
