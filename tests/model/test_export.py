"""ONNX export: every variant through onnxruntime matches torch (logits within 1e-3, decisions
on 99.9 % of valid cells) at another batch size than the export's, and ``predict --onnx`` runs
where torch cannot be imported.

The exporter takes 10-60 s a model here, so the suite exports one variant of each kind of
operator by default (AquaBEV, the Cartesian and metric-angular ablations, the prior; deformable
attention, lift-splat with the closed-form K inverse, the Gaussians' 2 x 2 inverse), and all
fifteen with ``AQUABEV_EXPORT_ALL=1``. ``benchmarks/bench_deploy.py`` checks every baseline at
its full tiny size on the demo's frames (docs/benchmarks.md).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from helpers.models import randomised

from aquabev.checkpoint import save_checkpoint
from aquabev.config import load_config
from aquabev.export import check_export, export_model, sample_inputs
from aquabev.model.baselines import TRANSFERRED
from aquabev.model.registry import build_model
from uscenes_tools.config import GridConfig, PolarConfig

pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

GRID = GridConfig(resolution=0.2)  # 50 x 75 cells: small graphs, fast exports
SMALL = ['model.pretrained="none"', "data.image_height=32", "data.image_width=56"]
NETWORK = ['model.encoder="resnet10t"', "model.embed_dim=16", "model.num_heads=2", "model.num_cross_layers=1",
           "model.aquabev.num_azimuth=24", "model.aquabev.num_range=24"]
# config -> overrides: AquaBEV, its ablations and the prior (which must export), and the seven
# transferred baselines at their tiny scale.
VARIANTS = {**{name: SMALL + NETWORK for name in ("aquabev", "cartesian", "polar", "polar_survival",
                                                  "polar_metric_angular", "polar_full_context")},
            "prior": SMALL, **{f"tiny_{name}": SMALL for name in TRANSFERRED}}


def _model(config: str):
    torch.manual_seed(0)
    cfg = load_config(config, VARIANTS[config])
    return randomised(build_model(cfg.model, GRID, PolarConfig(), cfg.data.image_size)), cfg


ONE_OF_EACH = {"aquabev", "cartesian", "polar_metric_angular", "prior", "tiny_bevformer", "tiny_occformer",
               "tiny_gaussianformer"}
EXPORT_ALL = bool(os.environ.get("AQUABEV_EXPORT_ALL"))


@pytest.mark.parametrize("config", [
    pytest.param(name, marks=[] if name in ONE_OF_EACH else pytest.mark.skipif(
        not EXPORT_ALL, reason="set AQUABEV_EXPORT_ALL=1 to export every variant")) for name in sorted(VARIANTS)])
def test_every_variant_exports_and_onnxruntime_matches_torch(config: str, tmp_path: Path) -> None:
    model, cfg = _model(config)
    path = export_model(model, cfg, tmp_path / "model.onnx")
    check = check_export(model, path, sample_inputs(model, cfg.data.image_size, batch=3, seed=1))
    assert check.passed, check.describe()


def test_predict_onnx_runs_without_torch_and_matches_the_checkpoint(tmp_path: Path) -> None:
    from aquabev.cli import main

    model, cfg = _model("aquabev")
    save_checkpoint(tmp_path / "best.pt", model, cfg, epoch=0)
    main(["export", "--checkpoint", str(tmp_path / "best.pt"), "--out", str(tmp_path / "model.onnx")])
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), np.random.default_rng(0).integers(0, 255, (60, 90, 3), dtype=np.uint8))
    main(["predict", "--checkpoint", str(tmp_path / "best.pt"), "--out", str(tmp_path / "torch"), str(image)])
    code = ("import sys; sys.modules['torch'] = None\n"
            "from aquabev.cli import main\n"
            f"main(['predict', '--onnx', {str(tmp_path / 'model.onnx')!r}, '--out', {str(tmp_path / 'onnx')!r}, "
            f"{str(image)!r}])\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
    ours, theirs = np.load(tmp_path / "onnx" / "frame_bev.npz"), np.load(tmp_path / "torch" / "frame_bev.npz")
    np.testing.assert_allclose(ours["probability"], theirs["probability"], atol=1e-4)
    np.testing.assert_array_equal(ours["valid"], theirs["valid"])
