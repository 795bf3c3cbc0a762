"""ONNX export of a checkpoint: what an ROV computer runs without the training stack.

The graph takes ``images`` ``(B, 3, H, W)`` float32 RGB in [0, 255] at the model's input size,
prepared as ``aquabev.camera.decode_resized`` prepares them (undistorted to their own K, area
resized); projection-based models also take ``camera_K`` ``(B, 3, 3)`` at the input size and
``T_ref_camera`` ``(B, 4, 4)``. Normalisation is inside the graph. It returns ``logits``
``(B, X, Y)``; the batch is dynamic. The model's metadata (``metadata_props``, read by
``aquabev.deploy.OnnxPredictor``) holds what a predictor needs besides the graph: input size,
grid and sector, the valid cells, the threshold, the normalisation, the config.

``check_export`` compares onnxruntime with torch on the same inputs: the largest logit
difference and the share of valid cells whose thresholded prediction agrees.
"""

from __future__ import annotations

import base64
import json
import logging
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from uscenes_tools.errors import ConfigError

from .checkpoint import load_model
from .config import ExperimentConfig
from .geometry import CameraGeometry, synthetic_geometry
from .metrics import THRESHOLD
from .model.interface import BevModel

log = logging.getLogger(__name__)

METADATA_FORMAT = "aquabev-onnx"
METADATA_VERSION = 1
MAX_LOGIT_DIFFERENCE = 1e-3  # the export's tolerances against torch
MIN_DECISION_AGREEMENT = 0.999


class GraphInputs(nn.Module):
    """The model with plain tensor inputs (ONNX has no dataclasses) and logits as its output."""

    def __init__(self, model: BevModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor, camera_K: torch.Tensor | None = None,
                T_ref_camera: torch.Tensor | None = None) -> torch.Tensor:
        geometry = None if camera_K is None else CameraGeometry(camera_K, T_ref_camera)
        return self.model(images, geometry).logits


def sample_inputs(model: BevModel, image_size: tuple[int, int], batch: int = 2, seed: int = 0
                  ) -> tuple[torch.Tensor, ...]:
    """Random images (and the demo rig's camera for projection models): the export's example
    inputs and the check's."""
    generator = torch.Generator().manual_seed(seed)
    images = torch.rand(batch, 3, *image_size, generator=generator) * 255
    if not model.uses_geometry:
        return (images,)
    geometry = synthetic_geometry(batch, image_size)
    return images, geometry.K, geometry.T_ref_camera


def metadata(model: BevModel, cfg: ExperimentConfig) -> dict[str, str]:
    """``metadata_props`` of the exported model (strings; JSON where structured)."""
    valid = model.valid.cpu().numpy().astype(bool)
    return {
        "format": METADATA_FORMAT,
        "format_version": str(METADATA_VERSION),
        "config": cfg.name,
        "variant": cfg.model.variant,
        "input_size": json.dumps(list(cfg.data.image_size)),  # (H, W)
        "input": "images (B, 3, H, W) float32 RGB in [0, 255], undistorted and area-resized "
                 "(aquabev.camera.decode_resized); camera_K (B, 3, 3) at the input size and "
                 "T_ref_camera (B, 4, 4) for projection models",
        "input_norm": cfg.model.input_norm,
        "uses_geometry": json.dumps(bool(model.uses_geometry)),
        "threshold": json.dumps(THRESHOLD),
        "grid": json.dumps(asdict(model.grid_spec)),
        "polar": json.dumps(asdict(model.polar_spec)),
        "valid_shape": json.dumps(list(valid.shape)),
        "valid_packbits": base64.b64encode(np.packbits(valid.ravel()).tobytes()).decode("ascii"),
    }


def export_model(model: BevModel, cfg: ExperimentConfig, out: Path) -> Path:
    """Write ``model`` as ONNX to ``out`` (atomically: a temporary file renamed at the end)."""
    import onnx

    model = model.eval().cpu()
    inputs = sample_inputs(model, cfg.data.image_size)
    names = ["images", "camera_K", "T_ref_camera"][:len(inputs)]
    batch = torch.export.Dim("batch", min=1)
    dynamic = {name: {0: batch} for name in names}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the exporter's deprecation and tracing chatter
        program = torch.onnx.export(GraphInputs(model), inputs, input_names=names, output_names=["logits"],
                                    dynamic_shapes=dynamic, dynamo=True, verbose=False)
    program.save(str(tmp))
    proto = onnx.load(str(tmp))
    for key, value in metadata(model, cfg).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(proto, str(tmp))
    tmp.replace(out)
    return out


@dataclass(frozen=True)
class ExportCheck:
    max_logit_difference: float
    decision_agreement: float  # share of valid cells (all frames) with the same p > 0.5

    @property
    def passed(self) -> bool:
        return self.max_logit_difference <= MAX_LOGIT_DIFFERENCE and self.decision_agreement >= MIN_DECISION_AGREEMENT

    def describe(self) -> str:
        return (f"max |logit difference| {self.max_logit_difference:.2e} (at most {MAX_LOGIT_DIFFERENCE:g}), "
                f"thresholded grids agree on {100 * self.decision_agreement:.3f} % of valid cells "
                f"(at least {100 * MIN_DECISION_AGREEMENT:g} %)")


def check_export(model: BevModel, onnx_path: Path, inputs: tuple[torch.Tensor, ...]) -> ExportCheck:
    """onnxruntime against torch on ``inputs``."""
    from .deploy import OnnxPredictor

    with torch.no_grad():
        expected = GraphInputs(model.eval().cpu())(*inputs).numpy()
    got = OnnxPredictor(onnx_path).logits(*(x.numpy() for x in inputs))
    valid = model.valid.cpu().numpy().astype(bool)
    agree = ((got > 0) == (expected > 0))[:, valid]
    return ExportCheck(float(np.abs(got - expected).max()), float(agree.mean()))


def export_checkpoint(checkpoint: Path, out: Path, check: bool = True) -> tuple[Path, ExportCheck | None]:
    """``aquabev export``: the checkpoint's network as ONNX at ``out``, checked against torch."""
    model, cfg, _ = load_model(checkpoint, "cpu")
    path = export_model(model, cfg, out)
    if not check:
        return path, None
    result = check_export(model, path, sample_inputs(model, cfg.data.image_size, batch=3, seed=1))
    if not result.passed:
        raise ConfigError(f"{checkpoint}: the ONNX export {path} differs from torch: {result.describe()}")
    return path, result

