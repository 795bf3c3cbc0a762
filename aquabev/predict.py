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

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from uscenes_tools.errors import ConfigError

from .camera import Calibration, Undistorter, load_image
from .checkpoint import load_model
from .deploy import write_prediction_files
from .evaluate import autocast_for, pick_device
from .geometry import CameraGeometry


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
        batch = torch.from_numpy(np.ascontiguousarray(pixels.transpose(0, 3, 1, 2))).to(dev).float()
        geometry = None if calibration is None else _geometry(calibration, cfg.data.image_size, len(paths)).to(dev)
        with torch.inference_mode(), autocast_for(dev, cfg.train.amp):
            probs = torch.sigmoid(model(batch, geometry).logits.float()).cpu().numpy()
        for path, prob in zip(paths, probs, strict=True):
            written.append(write_prediction_files(out / f"{path.stem}_bev", prob, valid, model.grid_spec))
    return written


def _geometry(calibration: Calibration, image_size: tuple[int, int], n: int) -> CameraGeometry:
    """``n`` copies of the calibration's camera at the model's input size (H, W)."""
    K = calibration.intrinsics_at(image_size)
    return CameraGeometry.stack(np.tile(K, (n, 1, 1)), np.tile(calibration.T_ref_camera, (n, 1, 1)))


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
