"""BEV occupancy for image files: ``<out>/<stem>_bev.png`` and ``<out>/<stem>_bev.npz``.

The npz holds ``probability`` ``(X, Y)`` float32, ``occupied`` ``(X, Y)`` bool (p > 0.5),
``valid`` ``(X, Y)`` bool (inside the polar sector) and the grid spec (``resolution``,
``x_min``, ``x_max``, ``y_min``, ``y_max``): cell (i, j) covers
``x in [x_min + i res, ...)`` forward and ``y in [y_min + j res, ...)`` to the left.

A projection-based model (``uses_geometry``) needs the camera: ``calibration`` is a
CameraInfo-style YAML or JSON file (ROS ``camera_calibration`` keys ``image_width``,
``image_height``, ``camera_matrix.data``, ``distortion_model``, ``distortion_coefficients.data``,
or ``width``, ``height``, ``K``, ``D``) plus ``T_ref_camera``, the 4 x 4 camera optical frame ->
BEV frame transform; or ``shard_frame`` takes all of it from a frame of a built session. The
image is undistorted and its K rescaled exactly as the training loader does.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from uscenes_tools.errors import ConfigError, FormatError

from .checkpoint import load_model
from .data import Lens, Undistorter, decode_resized
from .evaluate import THRESHOLD, autocast_for, pick_device
from .figures import save_probability_png
from .geometry import CameraGeometry, rescale_intrinsics

_ENCODINGS = {".jpg": "jpeg", ".jpeg": "jpeg", ".png": "png"}


@dataclass(frozen=True)
class Calibration:
    """A camera for prediction: lens at ``width`` x ``height`` and its pose in the BEV frame."""

    lens: Lens
    width: int
    height: int
    T_ref_camera: np.ndarray  # (4, 4)

    def geometry(self, image_size: tuple[int, int], n: int) -> CameraGeometry:
        """``n`` copies of this camera at the model's input size (H, W)."""
        K = rescale_intrinsics(self.lens.K, (self.width, self.height), (image_size[1], image_size[0]))
        return CameraGeometry.stack(np.tile(K, (n, 1, 1)), np.tile(self.T_ref_camera, (n, 1, 1)))


def _matrix(value, shape: tuple[int, ...], key: str, path: Path) -> np.ndarray:
    data = value.get("data") if isinstance(value, dict) else value
    try:
        out = np.asarray(data, dtype=np.float64).reshape(shape)
    except (TypeError, ValueError) as exc:
        raise FormatError(f"{path}: {key} is not a {'x'.join(map(str, shape))} matrix of numbers") from exc
    if not np.isfinite(out).all():
        raise FormatError(f"{path}: {key} is not finite")
    return out


def read_calibration(path: Path) -> Calibration:
    """A CameraInfo-style YAML / JSON calibration file plus ``T_ref_camera`` (module docstring)."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise FormatError(f"{path}: cannot be read ({exc})") from exc
    if Path(path).suffix.lower() == ".json":
        data = json.loads(text)
    else:
        from ruamel.yaml import YAML

        data = YAML(typ="safe").load(text)
    if not isinstance(data, dict):
        raise FormatError(f"{path}: expected a mapping of calibration keys")
    missing = [k for k in ("T_ref_camera",) if k not in data]
    if missing or not any(k in data for k in ("camera_matrix", "K")):
        raise FormatError(f"{path}: a calibration needs camera_matrix (or K), image_width / image_height "
                          "(or width / height) and T_ref_camera (4 x 4, camera optical frame -> BEV frame)")
    K = _matrix(data.get("camera_matrix", data.get("K")), (3, 3), "camera_matrix", path)
    D = np.asarray((data.get("distortion_coefficients") or {}).get("data", [])
                   if isinstance(data.get("distortion_coefficients"), dict) else data.get("D", []), np.float64)
    width, height = data.get("image_width", data.get("width")), data.get("image_height", data.get("height"))
    if not isinstance(width, int) or not isinstance(height, int) or width <= 0 or height <= 0:
        raise FormatError(f"{path}: image_width and image_height must be positive integers")
    model = str(data.get("distortion_model", "plumb_bob")) if np.any(D) else ""
    return Calibration(Lens(K, D, model), width, height, _matrix(data["T_ref_camera"], (4, 4), "T_ref_camera", path))


def shard_calibration(session_dir: Path, row: int) -> Calibration:
    """The camera of frame ``row`` of a built session (``uscenes_tools.store.FrameCamera``)."""
    from uscenes_tools.store import TargetsReader

    camera = TargetsReader(session_dir).camera(row)
    return Calibration(Lens(camera.K, camera.D, camera.distortion_model), camera.width, camera.height,
                       camera.T_ref_camera)


def load_image(path: Path, size: tuple[int, int], calibration: Calibration | None = None,
               undistorter: Undistorter | None = None) -> np.ndarray:
    """An image file -> ``(H, W, 3)`` uint8 RGB at the model's input size (undistorted with the
    calibration's lens when one is given)."""
    encoding = _ENCODINGS.get(path.suffix.lower())
    if encoding is None:
        raise FormatError(f"{path}: unsupported image type; expected {', '.join(sorted(_ENCODINGS))}")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FormatError(f"{path}: cannot be read ({exc})") from exc
    try:
        if calibration is None:
            return decode_resized(data, encoding, 0, 0, size)
        return decode_resized(data, encoding, calibration.width, calibration.height, size, calibration.lens,
                              undistorter)
    except FormatError as exc:
        raise FormatError(f"{path}: {exc}") from exc


def predict_images(checkpoint: Path, images: Sequence[Path], out: Path, device: str | None = None,
                   batch_size: int = 8, calibration: Calibration | None = None) -> list[Path]:
    """Predict every image; returns the written npz paths (PNG beside each)."""
    dev = pick_device(device)
    model, cfg, _ = load_model(checkpoint, dev)
    if model.uses_geometry and calibration is None:
        raise ConfigError(f"{checkpoint}: the {cfg.model.variant!r} model projects BEV cells into the image "
                          "and needs the camera: pass --calibration FILE (CameraInfo YAML/JSON plus "
                          "T_ref_camera) or --shard-frame SESSION_DIR:ROW")
    out.mkdir(parents=True, exist_ok=True)
    valid = model.valid.cpu().numpy()
    undistorter = Undistorter()
    written = []
    for start in range(0, len(images), batch_size):
        paths = [Path(p) for p in images[start:start + batch_size]]
        pixels = np.stack([load_image(p, cfg.data.image_size, calibration, undistorter) for p in paths])
        batch = torch.from_numpy(pixels).permute(0, 3, 1, 2).to(dev).float()
        geometry = None if calibration is None else calibration.geometry(cfg.data.image_size, len(paths)).to(dev)
        with torch.inference_mode(), autocast_for(dev, cfg.train.amp):
            probs = torch.sigmoid(model(batch, geometry).logits.float()).cpu().numpy()
        for path, prob in zip(paths, probs, strict=True):
            written.append(_write(out / f"{path.stem}_bev", prob, valid, model.grid_spec))
    return written


def _write(stem: Path, prob: np.ndarray, valid: np.ndarray, grid) -> Path:
    prob = np.where(valid, prob, 0.0).astype(np.float32)
    npz = stem.with_suffix(".npz")
    np.savez_compressed(npz, probability=prob, occupied=(prob > THRESHOLD) & valid, valid=valid,
                        resolution=grid.resolution, x_min=grid.x_min, x_max=grid.x_max,
                        y_min=grid.y_min, y_max=grid.y_max)
    save_probability_png(stem.with_suffix(".png"), prob, valid)
    return npz


def predict_session(checkpoint: Path, shards: Path, session: int, out: Path, device: str | None = None,
                    batch_size: int | None = None, num_workers: int = 2, encoding: str = "uint8",
                    progress: bool = True) -> Path:
    """Every frame of a built session -> a predictions store at ``out``
    (``aquabev.predictions_format``), in the frames' order, batched as ``aquabev eval`` batches
    them, so that ``aquabev score`` on it reproduces ``eval``."""
    from tqdm import tqdm

    from .data import ShardDataset
    from .evaluate import predict_batches
    from .predictions_format import PredictionsHeader, PredictionsWriter

    dev = pick_device(device)
    model, cfg, payload = load_model(checkpoint, dev)
    dataset = ShardDataset(shards, [session], cfg.data.image_size)
    reader = dataset.reader(0)
    producer = {"tool": "aquabev predict", "checkpoint": str(checkpoint), "config": cfg.name,
                "variant": cfg.model.variant, "epoch": payload.get("epoch")}
    header = PredictionsHeader(session=session, scenes=list(reader.scenes), grid=dataset.grid,
                               encoding=encoding, producer=producer)
    writer = PredictionsWriter(out, header, len(dataset), valid=model.valid.cpu().numpy())
    batches = predict_batches(model, dataset, range(len(dataset)), batch_size or cfg.train.eval_batch_size,
                              dev, num_workers, cfg.train.amp)
    with tqdm(total=len(dataset), unit="frame", desc=f"session {session}", disable=not progress) as bar:
        for batch, probs in batches:
            rows = batch["row"].numpy()
            writer.write(probs, reader.scene_index[rows], reader.frame_index[rows], reader.stamp_ns[rows])
            bar.update(len(probs))
    return writer.close()
