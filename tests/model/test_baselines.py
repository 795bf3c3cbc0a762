"""The seven transferred baselines of Table 1 at a tiny size: forward and backward, output
shape, every parameter trained; projection methods read the image exactly where the
projection of their reference points lands (cv2.projectPoints); the calibration-free one does
not depend on K."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from helpers.models import randomised

from aquabev.camera import pinhole_camera
from aquabev.config import load_config
from aquabev.geometry import CameraGeometry
from aquabev.model.baselines import TRANSFERRED
from aquabev.model.lifting import DeformableSampler, record_sampling
from aquabev.model.registry import VARIANTS, build_model
from uscenes_tools.config import GridConfig, PolarConfig
from uscenes_tools.errors import ConfigError

GRID = GridConfig(resolution=0.2)  # 50 x 75 cells: the tiny configs' volumes, four times fewer
PROJECTING = ("surroundocc", "bevformer", "voxformer", "monoscene", "tpvformer")
CAMERA = {"hfov_deg": 80.0, "pitch_deg": 14.0, "position": (-0.1, 0.05, 0.3)}


def _model(name: str):
    torch.manual_seed(0)
    # half size, random weights: fast, and geometry does not need the ImageNet weights
    cfg = load_config(f"tiny_{name}", ["data.image_height=32", "data.image_width=56", 'model.pretrained="none"'])
    return build_model(cfg.model, GRID, PolarConfig(), cfg.data.image_size), cfg.data.image_size


def _geometry(size, batch: int = 2, **camera) -> CameraGeometry:
    K, T = pinhole_camera(size, **{**CAMERA, **camera})
    return CameraGeometry.stack(np.tile(K, (batch, 1, 1)), np.tile(T, (batch, 1, 1)))


def _cv2_normalised(points: np.ndarray, K: np.ndarray, T_ref_camera: np.ndarray, size) -> np.ndarray:
    """Normalised (grid_sample) coordinates of the points in front of the camera (integer pixel
    centres: the image spans [-0.5, W - 0.5])."""
    T = np.linalg.inv(T_ref_camera)
    front = (points @ T[:3, :3].T + T[:3, 3])[:, 2] > 1e-3
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    pixels, _ = cv2.projectPoints(points[front].reshape(-1, 1, 3).astype(np.float64), rvec, T[:3, 3], K, np.zeros(5))
    h, w = size
    return (pixels.reshape(-1, 2) + 0.5) / np.array([w, h]) * 2 - 1


def test_every_method_is_registered_with_a_table_label() -> None:
    labels = {name: VARIANTS[name].label for name in TRANSFERRED}
    assert labels["gaussianformer"] == "GaussianFormer†"
    assert len(set(labels.values())) == 7
    for name in TRANSFERRED:  # a paper-scale config each, on the paper protocol
        assert load_config(name).model.variant == name
        assert load_config(name).model.encoder == load_config("paper").model.encoder


@pytest.mark.parametrize("name", TRANSFERRED)
def test_forward_backward_and_output_shape(name: str) -> None:
    model, size = _model(name)
    images = torch.rand(2, 3, *size) * 255
    out = model(images, _geometry(size))
    assert out.logits.shape == (2, *GRID.shape)
    target = (torch.rand(2, *GRID.shape) > 0.9).float()
    parts = model.loss(out, target, torch.ones_like(target))
    assert torch.isfinite(parts["loss"])
    parts["loss"].backward()
    # DDP (find_unused_parameters=False) needs every parameter in the graph.
    assert [n for n, p in model.named_parameters() if p.grad is None] == []


@pytest.mark.parametrize("name", PROJECTING)
def test_projection_methods_sample_at_the_projected_reference_points(name: str) -> None:
    model, size = _model(name)
    for module in model.modules():
        if isinstance(module, DeformableSampler) and module.tag == "image":
            module.zero_offsets()
    K, T = pinhole_camera(size, **CAMERA)
    expected = torch.from_numpy(_cv2_normalised(model.reference_points().reshape(-1, 3).numpy(), K, T, size)).float()
    expected = expected[(expected.abs() <= 1).all(1)]
    with torch.no_grad(), record_sampling() as calls:
        model(torch.rand(1, 3, *size) * 255, _geometry(size, batch=1))
    sampled = torch.cat([loc.reshape(-1, 2) for tag, loc in calls if tag == "image"])
    sampled = sampled[(sampled.abs() <= 1).all(1)]
    assert len(sampled) and len(expected)
    # Every image read lands on the projection of a reference point ...
    # (to float32 precision: 1e-3 is 0.03 px here) ...
    assert torch.cdist(sampled.unique(dim=0), expected).min(1).values.max() < 1e-3
    if name != "voxformer":  # ... and every reference point in view is read (VoxFormer: only proposals)
        assert torch.cdist(expected, sampled.unique(dim=0)).min(1).values.max() < 1e-3


@pytest.mark.parametrize("name", ("occformer", "voxformer"))
def test_lift_splat_frustum_points_project_back_onto_their_pixels(name: str) -> None:
    model, size = _model(name)
    K, T = pinhole_camera(size, **CAMERA)
    with torch.no_grad(), record_sampling() as calls:
        model(torch.rand(1, 3, *size) * 255, _geometry(size, batch=1))
    recorded = dict(calls)
    pixels, points = recorded["splat_pixels"].numpy(), recorded["splat_points"][0].numpy()  # (P, 2), (D, P, 3)
    h, w = size
    for depth_bin in points:
        normalised = _cv2_normalised(depth_bin, K, T, size)
        np.testing.assert_allclose((normalised + 1) / 2 * np.array([w, h]) - 0.5, pixels, atol=1e-3)


def test_the_calibration_free_method_does_not_depend_on_the_camera() -> None:
    model, size = _model("gaussianformer")
    model = randomised(model)
    images = torch.rand(2, 3, *size) * 255
    with torch.no_grad():
        a = model(images, _geometry(size)).logits
        b = model(images, _geometry(size, hfov_deg=50.0, pitch_deg=30.0, position=(1.0, -0.5, 0.8))).logits
        c = model(images, None).logits
        other = model(torch.rand(2, 3, *size) * 255, _geometry(size)).logits
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    torch.testing.assert_close(a, c, rtol=0, atol=0)
    assert (a - other).abs().max() > 1e-4  # it does read the image: the test above could fail
    assert not model.uses_geometry


@pytest.mark.parametrize("name", (*PROJECTING[:1], "occformer"))
def test_projection_methods_refuse_a_batch_without_geometry(name: str) -> None:
    model, size = _model(name)
    with pytest.raises(ConfigError, match="needs the camera geometry"):
        model(torch.rand(1, 3, *size) * 255)


@pytest.mark.parametrize("name", (*PROJECTING, "occformer"))
def test_projection_methods_see_the_camera(name: str) -> None:
    """The same image through another camera gives another BEV (the geometry is used)."""
    model, size = _model(name)
    model = randomised(model)
    images = torch.rand(1, 3, *size) * 255
    with torch.no_grad():
        a = model(images, _geometry(size, batch=1)).logits
        b = model(images, _geometry(size, batch=1, pitch_deg=25.0)).logits
    assert (a - b).abs().max() > 1e-4


def test_gaussian_scales_stay_inside_their_bounds_and_keep_their_gradient() -> None:
    """A hard clamp stopped the gradient of every Gaussian at a bound, and at the upper one it
    kept them there: the two-frame overfit reached Observed IoU 0 with every scale at the cap."""
    model, size = _model("gaussianformer")
    with torch.no_grad():
        model.scale_logit[:8].fill_(50.0)  # far past the upper bound
        model.scale_logit[8:16].fill_(-50.0)
    gs = model.gaussians(model.encoder(torch.rand(1, 3, *size) * 255))
    scale = gs["scale"].detach()
    assert float(scale.min()) >= 0.05 - 1e-6 and float(scale.max()) <= model.max_scale + 1e-6
    gs["scale"][0, 16:].sum().backward()
    assert model.scale_logit.grad[16:].abs().min() > 0


@pytest.mark.slow
def test_gaussianformer_overfits_two_frames(shard_root) -> None:
    """Visible IoU also scores the never-supervised unknown cells, so it is not the target here.
    200 steps: Gaussians must move onto the 1.7 % occupied cells, slower than a dense decoder."""
    from aquabev.config import ModelConfig
    from aquabev.data import ShardDataset, to_train_batch
    from aquabev.evaluate import evaluate_model

    torch.manual_seed(0)
    ds = ShardDataset(shard_root, [2], (48, 80))
    cfg = ModelConfig(variant="gaussianformer", encoder="resnet10t", embed_dim=32, num_heads=2, num_cross_layers=1,
                      feature_levels=(-1,))
    model = build_model(cfg, ds.grid, ds.polar, (48, 80))
    batch = to_train_batch(torch.utils.data.default_collate(ds.__getitems__([0, 1])), torch.device("cpu"))
    optimizer = torch.optim.AdamW(model.parameters(), lr=5e-3)
    model.train()
    for _ in range(200):
        loss = model.loss(model(batch.images, batch.geometry), batch.target, batch.weight)["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    summary = evaluate_model(model, ds, [0, 1], batch_size=2).summary
    assert summary["observed_iou"] > 0.95, summary
