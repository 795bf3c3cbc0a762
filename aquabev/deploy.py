"""The deployment path: an exported model (``aquabev export``) run by onnxruntime alone.

Imports numpy, OpenCV and onnxruntime, never torch: this is what runs on an ROV computer
without the training stack (``tests/model/test_export.py`` runs it where ``import torch``
fails). ``OnnxPredictor`` reads the model's metadata (``aquabev.export.metadata``) and turns
images, prepared as the training loader prepares them (``aquabev.camera``), into BEV
occupancy probabilities.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from uscenes_tools.config import GridConfig
from uscenes_tools.errors import ConfigError, FormatError

from .camera import Calibration, Undistorter, load_image
from .metrics import THRESHOLD


class OnnxPredictor:
    """An exported AquaBEV model in onnxruntime (CPU unless ``providers`` says otherwise)."""

    def __init__(self, path: Path, providers: Sequence[str] = ("CPUExecutionProvider",)) -> None:
        import onnxruntime

        self.path = Path(path)
        if not self.path.is_file():
            raise FormatError(f"{self.path}: ONNX model not found")
        try:
            self.session = onnxruntime.InferenceSession(str(self.path), providers=list(providers))
        except Exception as exc:  # onnxruntime raises its own exception types for a bad file
            raise FormatError(f"{self.path}: not a readable ONNX model ({exc})") from exc
        meta = self.session.get_modelmeta().custom_metadata_map
        if meta.get("format") != "aquabev-onnx":
            raise FormatError(f"{self.path}: not exported by `aquabev export` (no aquabev-onnx metadata)")
        self.metadata = meta
        self.config, self.variant = meta["config"], meta["variant"]
        self.image_size: tuple[int, int] = tuple(json.loads(meta["input_size"]))  # type: ignore[assignment]
        self.uses_geometry: bool = json.loads(meta["uses_geometry"])
        self.threshold: float = json.loads(meta["threshold"])
        self.grid = GridConfig(**{k: v for k, v in json.loads(meta["grid"]).items() if k != "shape"})
        shape = tuple(json.loads(meta["valid_shape"]))
        bits = np.frombuffer(base64.b64decode(meta["valid_packbits"]), np.uint8)
        self.valid = np.unpackbits(bits)[:int(np.prod(shape))].reshape(shape).astype(bool)
        self.input_names = [i.name for i in self.session.get_inputs()]

    def logits(self, images: np.ndarray, camera_K: np.ndarray | None = None,
               T_ref_camera: np.ndarray | None = None) -> np.ndarray:
        """``(B, 3, H, W)`` float RGB in [0, 255] (and the cameras) -> ``(B, X, Y)`` logits."""
        feeds = {"images": np.ascontiguousarray(images, dtype=np.float32)}
        if self.uses_geometry:
            if camera_K is None or T_ref_camera is None:
                raise ConfigError(f"{self.path}: the {self.variant!r} model projects BEV cells into the image "
                                  "and needs camera_K and T_ref_camera")
            feeds["camera_K"] = np.ascontiguousarray(camera_K, dtype=np.float32)
            feeds["T_ref_camera"] = np.ascontiguousarray(T_ref_camera, dtype=np.float32)
        return self.session.run(["logits"], feeds)[0]

    def probabilities(self, rgb: np.ndarray, calibration: Calibration | None = None) -> np.ndarray:
        """``(B, H, W, 3)`` uint8 RGB at the input size -> ``(B, X, Y)`` float32 probabilities,
        0 outside the valid cells."""
        images = rgb.transpose(0, 3, 1, 2).astype(np.float32)
        K = T = None
        if calibration is not None:
            K = np.tile(calibration.intrinsics_at(self.image_size), (len(rgb), 1, 1))
            T = np.tile(calibration.T_ref_camera, (len(rgb), 1, 1))
        logits = self.logits(images, K, T)
        sigmoid = np.exp(-np.logaddexp(0.0, -logits))  # 1 / (1 + e^-x) without overflow
        return np.where(self.valid, sigmoid, 0.0).astype(np.float32)


def predict_images_onnx(model_path: Path, images: Sequence[Path], out: Path, batch_size: int = 8,
                        calibration: Calibration | None = None) -> list[Path]:
    """``aquabev predict --onnx``: the files ``aquabev predict`` writes, from the ONNX model."""
    predictor = OnnxPredictor(model_path)
    if predictor.uses_geometry and calibration is None:
        raise ConfigError(f"{model_path}: the {predictor.variant!r} model projects BEV cells into the image "
                          "and needs the camera: pass --calibration FILE or --shard-frame SESSION_DIR:ROW")
    out.mkdir(parents=True, exist_ok=True)
    undistorter, written = Undistorter(), []
    for start in range(0, len(images), batch_size):
        paths = [Path(p) for p in images[start:start + batch_size]]
        rgb = np.stack([load_image(p, predictor.image_size, calibration, undistorter) for p in paths])
        for path, prob in zip(paths, predictor.probabilities(rgb, calibration), strict=True):
            written.append(write_prediction_files(out / f"{path.stem}_bev", prob, predictor.valid, predictor.grid))
    return written


def write_prediction_files(stem: Path, prob: np.ndarray, valid: np.ndarray, grid: GridConfig) -> Path:
    """``<stem>.npz`` (probability, occupied, valid, the grid spec) and ``<stem>.png``."""
    from .figures import save_probability_png

    prob = np.where(valid, prob, 0.0).astype(np.float32)
    npz = stem.with_suffix(".npz")
    np.savez_compressed(npz, probability=prob, occupied=(prob > THRESHOLD) & valid, valid=valid,
                        resolution=grid.resolution, x_min=grid.x_min, x_max=grid.x_max,
                        y_min=grid.y_min, y_max=grid.y_max)
    save_probability_png(stem.with_suffix(".png"), prob, valid)
    return npz
