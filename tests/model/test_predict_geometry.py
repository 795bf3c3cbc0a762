"""``aquabev predict`` for projection-based models: the camera from a calibration file or a
shard frame, and a clear refusal without one."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from ruamel.yaml import YAML

from aquabev.camera import pinhole_camera, read_calibration
from aquabev.checkpoint import save_checkpoint
from aquabev.cli import main
from aquabev.config import load_config
from aquabev.model.registry import build_model
from uscenes_tools.config import GridConfig, PolarConfig

SMALL = ['model.encoder="resnet10t"', 'model.pretrained="none"', "model.embed_dim=16", "model.num_heads=2", "model.num_cross_layers=1",
         "data.image_height=32", "data.image_width=48"]


def _calibration_file(path: Path, width: int = 80, height: int = 48) -> np.ndarray:
    K, T = pinhole_camera((height, width))
    YAML(typ="safe").dump({
        "image_width": width, "image_height": height, "camera_name": "cam",
        "camera_matrix": {"rows": 3, "cols": 3, "data": K.ravel().tolist()},
        "distortion_model": "plumb_bob", "distortion_coefficients": {"rows": 1, "cols": 5,
                                                                     "data": [-0.1, 0.01, 0.0, 0.0, 0.0]},
        "T_ref_camera": T.tolist()}, path)
    return K


def test_a_ros_calibration_file_reads_with_its_transform(tmp_path: Path) -> None:
    K = _calibration_file(tmp_path / "camera.yaml")
    cal = read_calibration(tmp_path / "camera.yaml")
    np.testing.assert_allclose(cal.lens.K, K)
    assert cal.lens.model == "plumb_bob" and (cal.width, cal.height) == (80, 48)
    np.testing.assert_allclose(cal.intrinsics_at((32, 48))[0, 0], K[0, 0] * 48 / 80, rtol=1e-12)
    (tmp_path / "bad.json").write_text(json.dumps({"K": K.ravel().tolist(), "width": 80, "height": 48}))
    with pytest.raises(Exception, match="T_ref_camera"):
        read_calibration(tmp_path / "bad.json")


def test_predict_needs_the_camera_for_a_projection_model(tmp_path: Path, shard_root: Path, capsys) -> None:
    cfg = load_config("tiny_bevformer", SMALL)
    model = build_model(cfg.model, GridConfig(), PolarConfig(), cfg.data.image_size)
    checkpoint = tmp_path / "best.pt"
    save_checkpoint(checkpoint, model, cfg, epoch=0, step=0)
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), np.full((48, 80, 3), 90, np.uint8))
    with pytest.raises(SystemExit) as exit_info:
        main(["predict", "--checkpoint", str(checkpoint), str(image), "--out", str(tmp_path / "p0"), "--device", "cpu"])
    assert exit_info.value.code == 2 and "--calibration" in capsys.readouterr().err
    _calibration_file(tmp_path / "camera.yaml")
    main(["predict", "--checkpoint", str(checkpoint), str(image), "--out", str(tmp_path / "p1"), "--device", "cpu",
          "--calibration", str(tmp_path / "camera.yaml")])
    main(["predict", "--checkpoint", str(checkpoint), str(image), "--out", str(tmp_path / "p2"), "--device", "cpu",
          "--shard-frame", f"{shard_root / 'session_04'}:0"])
    for out in ("p1", "p2"):
        assert np.load(tmp_path / out / "frame_bev.npz")["probability"].shape == GridConfig().shape
