"""BEV occupancy for image files: ``<out>/<stem>_bev.png`` and ``<out>/<stem>_bev.npz``.

The npz holds ``probability`` ``(X, Y)`` float32, ``occupied`` ``(X, Y)`` bool (p > 0.5),
``valid`` ``(X, Y)`` bool (inside the polar sector) and the grid spec (``resolution``,
``x_min``, ``x_max``, ``y_min``, ``y_max``): cell (i, j) covers
``x in [x_min + i res, ...)`` forward and ``y in [y_min + j res, ...)`` to the left.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from uscenes_tools.errors import FormatError

from .checkpoint import load_model
from .data import decode_resized
from .evaluate import THRESHOLD, autocast_for, pick_device
from .figures import save_probability_png

_ENCODINGS = {".jpg": "jpeg", ".jpeg": "jpeg", ".png": "png"}


def load_image(path: Path, size: tuple[int, int]) -> np.ndarray:
    """An image file -> ``(H, W, 3)`` uint8 RGB at the model's input size."""
    encoding = _ENCODINGS.get(path.suffix.lower())
    if encoding is None:
        raise FormatError(f"{path}: unsupported image type; expected {', '.join(sorted(_ENCODINGS))}")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FormatError(f"{path}: cannot be read ({exc})") from exc
    try:
        return decode_resized(data, encoding, 0, 0, size)
    except FormatError as exc:
        raise FormatError(f"{path}: {exc}") from exc


def predict_images(checkpoint: Path, images: Sequence[Path], out: Path, device: str | None = None,
                   batch_size: int = 8) -> list[Path]:
    """Predict every image; returns the written npz paths (PNG beside each)."""
    dev = pick_device(device)
    model, cfg, _ = load_model(checkpoint, dev)
    out.mkdir(parents=True, exist_ok=True)
    valid = model.valid.cpu().numpy()
    written = []
    for start in range(0, len(images), batch_size):
        paths = [Path(p) for p in images[start:start + batch_size]]
        pixels = np.stack([load_image(p, cfg.data.image_size) for p in paths])
        batch = torch.from_numpy(pixels).permute(0, 3, 1, 2).to(dev).float()
        with torch.inference_mode(), autocast_for(dev, cfg.train.amp):
            probs = torch.sigmoid(model(batch).logits.float()).cpu().numpy()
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
