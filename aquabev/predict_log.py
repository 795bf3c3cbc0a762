"""``aquabev predict --log``: a model run on a recorded log, written as an MCAP for Foxglove.

The log is read and aligned by ``uscenes-tools``' own ingest with a pipeline definition, as
``build-targets`` reads it, and every RGB frame that has a camera (``build.scene_camera``:
the same K and ``T_ref_camera`` the build stores; ``build.frame_has_camera``) is predicted.
The image is prepared as the training loader prepares a stored one (``aquabev.camera``), so a
frame's prediction here equals its prediction from the shards. The MCAP is on the log's own
timeline (each message at the RGB message's log time, stamped with the frame's stamp):

- ``/uscenes/camera/image``, ``/uscenes/camera/camera_info``: the log's image and calibration;
- ``/aquabev/prediction`` (``nav_msgs/OccupancyGrid`` in the BEV frame ``uscenes_ref``):
  round(100 p) inside the model's valid cells, -1 outside;
- ``/tf`` (``world -> base`` where the frame has a pose) and ``/tf_static`` (the rig, and
  ``sonar -> uscenes_ref``), so the grid sits where it belongs in the 3-D panel.

With the built session of the log (``targets``), per frame that has targets:

- ``/uscenes/target/grid``: the target, as ``uscenes-tools export-mcap`` writes it;
- ``/aquabev/comparison`` (``sensor_msgs/Image``, rgb8, one pixel per cell, forward up):
  agreement and errors inside the visible cells (``COMPARISON_COLOURS``);
- ``/aquabev/visible_iou`` (``std_msgs/Float64``): the frame's Visible IoU, for the plot panel.

``docs/foxglove_layout.json`` opens these topics side by side.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from uscenes_tools.align import AlignedFrame, align_scene
from uscenes_tools.build import frame_has_camera, scene_camera
from uscenes_tools.config import load_pipeline
from uscenes_tools.errors import ConfigError
from uscenes_tools.files import scene_name
from uscenes_tools.geometry import invert_transform
from uscenes_tools.qa.export import (
    REF_FRAME,
    TOPIC_GRID,
    TOPIC_IMAGE,
    TOPIC_TF,
    TOPIC_TF_STATIC,
    SceneMcapWriter,
    occupancy_grid_message,
    occupancy_values,
    static_tree,
    transform_record,
)
from uscenes_tools.qa.render import SceneReplay
from uscenes_tools.records import ImageFrame
from uscenes_tools.rosio import read_streams
from uscenes_tools.rosio.source import DEFAULT_OPTIONS, ReaderOptions
from uscenes_tools.store import FrameCamera, TargetsReader
from uscenes_tools.targets_format import OCCUPIED

from .camera import Lens, Undistorter, decode_resized, rescale_intrinsics
from .checkpoint import load_model
from .evaluate import autocast_for, pick_device
from .figures import display
from .geometry import CameraGeometry
from .metrics import THRESHOLD, confusion, iou

log = logging.getLogger(__name__)

TOPIC_PREDICTION = "/aquabev/prediction"
TOPIC_COMPARISON = "/aquabev/comparison"
TOPIC_VISIBLE_IOU = "/aquabev/visible_iou"
# Comparison image, per visible cell: hit (both occupied), miss (target occupied, predicted
# free), false alarm (predicted occupied, target not), agreement on free / unknown; black
# outside the visible cells.
COMPARISON_COLOURS = {"hit": (60, 200, 90), "miss": (220, 50, 50), "false_alarm": (250, 200, 40),
                      "free": (70, 70, 80), "outside": (0, 0, 0)}


@dataclass(frozen=True)
class LogPrediction:
    """What ``predict_log`` wrote, and how fast."""

    path: Path
    scene: str
    frames: int  # RGB frames in the log
    predicted: int  # frames with a camera: one prediction grid each
    scored: int  # frames with targets (with ``targets``)
    mean_visible_iou: float | None
    seconds: float
    camera_hz: float  # the log's RGB rate

    @property
    def frames_per_s(self) -> float:
        return self.predicted / self.seconds if self.seconds > 0 else math.inf

    @property
    def real_time_factor(self) -> float:
        """Frames predicted per second over frames recorded per second (1: keeps up)."""
        return self.frames_per_s / self.camera_hz if self.camera_hz > 0 else math.inf


def prediction_values(prob: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``(X, Y)`` probabilities -> OccupancyGrid data: round(100 p) inside ``valid``, -1 outside."""
    values = np.where(valid, np.rint(100.0 * prob), -1).astype(np.int8)
    return values.T.ravel()  # rows along the map's y axis (qa.export's layout)


def comparison_image(prob: np.ndarray, grid: np.ndarray, visible: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``(X, Y, 3)`` uint8 display image (forward up) of prediction against target."""
    predicted, occupied = prob > THRESHOLD, grid == OCCUPIED
    region = visible & valid
    out = np.zeros((*grid.shape, 3), np.uint8)
    for name, cells in (("free", region & ~predicted & ~occupied), ("hit", region & predicted & occupied),
                        ("miss", region & ~predicted & occupied), ("false_alarm", region & predicted & ~occupied)):
        out[cells] = COMPARISON_COLOURS[name]
    return np.ascontiguousarray(display(out))


def frame_visible_iou(prob: np.ndarray, grid: np.ndarray, visible: np.ndarray, valid: np.ndarray) -> float:
    """The frame's Visible IoU (``aquabev.metrics``: unknown cells count as not occupied)."""
    return iou(*confusion(prob > THRESHOLD, grid == OCCUPIED, visible & valid))


def camera_rate_hz(frames: Sequence[AlignedFrame]) -> float:
    stamps = np.array([f.stamp_ns for f in frames], dtype=np.int64)
    span = (stamps.max() - stamps.min()) / 1e9 if len(stamps) > 1 else 0.0
    return (len(stamps) - 1) / span if span > 0 else 0.0


class _Targets:
    """The built session's frames of one scene, by frame index (stamps checked)."""

    def __init__(self, session_dir: Path, scene: str) -> None:
        self.reader = TargetsReader(session_dir)
        if scene not in self.reader.scenes:
            raise ConfigError(f"{session_dir}: no scene {scene!r} (the log's name); scenes: "
                              f"{', '.join(self.reader.scenes)}")
        k = self.reader.scenes.index(scene)
        rows = np.flatnonzero(self.reader.scene_index == k)
        self.rows = {int(self.reader.frame_index[r]): int(r) for r in rows}

    def row(self, frame: AlignedFrame) -> int | None:
        row = self.rows.get(frame.frame_index)
        if row is not None and int(self.reader.stamp_ns[row]) != frame.stamp_ns:
            raise ConfigError(f"{self.reader.path}: frame {frame.frame_index} has stamp "
                              f"{int(self.reader.stamp_ns[row])}, the log's {frame.stamp_ns}: built from another log?")
        return row


def _batches(frames: Sequence[AlignedFrame], size: int) -> Iterator[Sequence[AlignedFrame]]:
    for start in range(0, len(frames), size):
        yield frames[start:start + size]


def predict_log(checkpoint: Path, log_path: Path, out: Path, pipeline: str = "uscenes",
                overrides: Sequence[str] = (), targets: Path | None = None, device: str | None = None,
                batch_size: int | None = None, options: ReaderOptions | None = None,
                progress: bool = True) -> LogPrediction:
    """Predict every frame of ``log_path`` that has a camera; write the MCAP ``out``."""
    from tqdm import tqdm

    cfg = load_pipeline(pipeline, list(overrides))
    streams = read_streams(log_path, cfg, options or DEFAULT_OPTIONS)
    alignment = align_scene(streams.images, streams.scans, streams.poses, streams.static_transforms,
                            streams.camera_info, cfg)
    camera = scene_camera(streams.camera_info, alignment.extrinsics)
    if camera is None:
        missing = alignment.extrinsics.missing(cfg) or f"no camera_info on {cfg.topics.camera_info}"
        raise ConfigError(f"{log_path}: no camera to predict with ({missing})")
    scene = scene_name(log_path)
    truth = _Targets(targets, scene) if targets is not None else None
    dev = pick_device(device)
    model, exp, _ = load_model(checkpoint, dev)
    if model.grid_spec != cfg.grid:
        raise ConfigError(f"{checkpoint}: trained on grid {model.grid_spec}, the pipeline {pipeline!r} "
                          f"builds {cfg.grid}")
    frames = [f for f in alignment.frames if frame_has_camera(f)]
    valid = model.valid.cpu().numpy()
    replay = SceneReplay(scene, alignment, streams.camera_info, 0, tuple(streams.static_transforms))
    T_ref_base = invert_transform(alignment.extrinsics.T_base_sonar @ alignment.extrinsics.T_sonar_ref)
    predictor = _FramePredictor(model, camera, exp.data.image_size, dev, exp.train.amp)
    ious: list[float] = []
    started = time.perf_counter()
    with SceneMcapWriter(out, cfg.grid) as mcap, tqdm(total=len(frames), unit="frame", desc=scene,
                                                      disable=not progress) as bar:
        for batch in _batches(frames, batch_size or exp.train.eval_batch_size):
            if mcap.counts.get(TOPIC_TF_STATIC, 0) == 0:
                mcap.write_static(static_tree(replay, cfg), batch[0].image.log_time_ns)
                mcap.write_camera_info(streams.camera_info, batch[0].image.log_time_ns)
            for frame, prob in zip(batch, predictor(batch), strict=True):
                _write_frame(mcap, frame, prob, valid, cfg.frames.world, cfg.frames.base, T_ref_base)
                row = truth.row(frame) if truth is not None else None
                if row is not None:
                    ious.append(_write_comparison(mcap, frame, prob, valid, truth.reader, row))
            bar.update(len(batch))
    seconds = time.perf_counter() - started
    scored = [v for v in ious if not math.isnan(v)]
    return LogPrediction(out, scene, len(alignment.frames), len(frames), len(ious),
                         float(np.mean(scored)) if scored else None, seconds, camera_rate_hz(alignment.frames))


class _FramePredictor:
    """Aligned frames -> probabilities ``(B, X, Y)``, images prepared as the loader prepares them."""

    def __init__(self, model, camera: FrameCamera, image_size: tuple[int, int], device: torch.device,
                 amp: bool) -> None:
        self.model, self.device, self.amp, self.image_size = model, device, amp, image_size
        self.camera = camera
        self.lens = Lens(camera.K, camera.D, camera.distortion_model)
        self.K = rescale_intrinsics(camera.K, (camera.width, camera.height), (image_size[1], image_size[0]))
        self.undistorter = Undistorter()

    def __call__(self, frames: Sequence[AlignedFrame]) -> np.ndarray:
        pixels = np.stack([decode_resized(f.image.data, f.image.encoding, self.camera.width, self.camera.height,
                                          self.image_size, self.lens, self.undistorter) for f in frames])
        # Contiguous (B, 3, H, W), as the loader's batches: a permuted view would pick other
        # conv kernels and change the last bits.
        images = torch.from_numpy(np.ascontiguousarray(pixels.transpose(0, 3, 1, 2))).to(self.device).float()
        n = len(frames)
        geometry = CameraGeometry.stack(np.tile(self.K, (n, 1, 1)), np.tile(self.camera.T_ref_camera, (n, 1, 1)))
        with torch.inference_mode(), autocast_for(self.device, self.amp):
            logits = self.model(images, geometry.to(self.device)).logits
        return torch.sigmoid(logits.float()).cpu().numpy()


def _write_frame(mcap: SceneMcapWriter, frame: AlignedFrame, prob: np.ndarray, valid: np.ndarray,
                 world: str, base: str, T_ref_base: np.ndarray) -> None:
    t, log_time = frame.stamp_ns, frame.image.log_time_ns
    if frame.T_world_ref is not None:  # no pose, no TF: the grid stays in the BEV frame
        tf = transform_record(frame.T_world_ref @ T_ref_base, world, base, t)
        mcap.write(TOPIC_TF, *mcap.builder.tf(TOPIC_TF, [tf]), log_time)
    image = ImageFrame(stamp_ns=t, log_time_ns=log_time, frame_id=frame.image.frame_id,
                       encoding=frame.image.encoding, data=frame.image.data, width=frame.width, height=frame.height)
    mcap.write(TOPIC_IMAGE, *mcap.builder.image(TOPIC_IMAGE, image), log_time)
    grid_msg = occupancy_grid_message(mcap.builder, TOPIC_PREDICTION, prediction_values(prob, valid), t, mcap.grid)
    mcap.write(TOPIC_PREDICTION, "nav_msgs/msg/OccupancyGrid", grid_msg, log_time)


def _write_comparison(mcap: SceneMcapWriter, frame: AlignedFrame, prob: np.ndarray, valid: np.ndarray,
                      reader: TargetsReader, row: int) -> float:
    """Target grid, comparison image and Visible IoU of a frame with targets; returns the IoU."""
    t, log_time = frame.stamp_ns, frame.image.log_time_ns
    grid, _observed, visible = reader.targets(row)
    target_msg = occupancy_grid_message(mcap.builder, TOPIC_GRID, occupancy_values(grid), t, mcap.grid)
    mcap.write(TOPIC_GRID, "nav_msgs/msg/OccupancyGrid", target_msg, log_time)
    picture = comparison_image(prob, grid, visible, valid)
    image = ImageFrame(stamp_ns=t, log_time_ns=log_time, frame_id=REF_FRAME, encoding="rgb8",
                       data=picture.tobytes(), width=picture.shape[1], height=picture.shape[0])
    mcap.write(TOPIC_COMPARISON, *mcap.builder.image(TOPIC_COMPARISON, image), log_time)
    value = frame_visible_iou(prob, grid, visible, valid)
    msg = mcap.builder.types["std_msgs/msg/Float64"](data=float(value))
    mcap.write(TOPIC_VISIBLE_IOU, "std_msgs/msg/Float64", msg, log_time)
    return value
