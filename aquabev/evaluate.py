"""Evaluation under the paper's protocol: predictions thresholded at 0.5, metrics of
``aquabev.metrics`` (dataset-summed IoUs), per-frame rows, a results table, a figure.

``evaluate`` writes into its output directory::

    metrics.json       dataset metrics (plus ``logit_spread``, see ``LogitSpread``), the
                       checkpoint, sessions and metric definitions; with ``shuffle_images``
                       also ``shuffle``: the same model with every frame given an image of
                       another scene (``aquabev.shuffle``) and what that costs
    frames.parquet     one row per frame: identity, TP/FP/FN and IoU per region, bF1, Chamfer
    table.md/.tex      a Table-1-style row for this model
    qualitative.png    RGB | prediction | target for a few frames
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator, Sequence
from contextlib import nullcontext
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from torch.utils.data import DataLoader

from uscenes_tools.targets_format import encode_cells

from . import metrics as metrics_mod
from .checkpoint import load_model
from .data import ShardDataset, batch_geometry, sequential_batches
from .metrics import THRESHOLD, LogitSpread, MetricAccumulator, json_safe
from .model.interface import BevModel
from .model.registry import VARIANTS
from .tables import results_table

log = logging.getLogger(__name__)



def autocast_for(device: torch.device, amp: bool):
    """bfloat16 autocast on CUDA when ``amp``; a no-op context elsewhere (CPU runs in fp32)."""
    if amp and device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return nullcontext()


def pick_device(name: str | None = None) -> torch.device:
    """``name`` ("cpu", "cuda", "cuda:1", ...) or CUDA when available, else CPU.

    On CPU this also flushes denormal floats to zero: randomly initialised residual stages
    produce them, and x86 CPUs compute them at a small fraction of normal speed (a 5x slower
    backbone was measured). Every command that runs a model picks its device here.
    """
    device = torch.device(name if name and name != "auto" else "cuda" if torch.cuda.is_available() else "cpu")
    if device.type == "cpu":
        torch.set_flush_denormal(True)
    return device


def predict_batches(model: BevModel, dataset: ShardDataset, indices: Sequence[int], batch_size: int,
                    device: torch.device, num_workers: int = 0, amp: bool = True
                    ) -> Iterator[tuple[dict[str, torch.Tensor], np.ndarray]]:
    """Yield (batch as loaded, probabilities ``(B, X, Y)`` float32) over ``indices`` in order."""
    loader = DataLoader(dataset, batch_sampler=sequential_batches(indices, batch_size),
                        num_workers=num_workers, pin_memory=device.type == "cuda")
    model.eval()
    with torch.inference_mode():
        for batch in loader:
            with autocast_for(device, amp):
                logits = model(batch["image"].to(device, non_blocking=True).float(),
                               batch_geometry(batch, device)).logits
            yield batch, torch.sigmoid(logits.float()).cpu().numpy()


@dataclass
class EvalResult:
    summary: dict[str, float]
    rows: list[dict[str, Any]]
    examples: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]  # image, prob, grid, valid


def evaluate_model(model: BevModel, dataset: ShardDataset, indices: Sequence[int] | None = None,
                   batch_size: int = 32, device: torch.device | None = None, num_workers: int = 0,
                   amp: bool = True, example_indices: Sequence[int] = ()) -> EvalResult:
    """Metrics of ``model`` over ``dataset`` (all frames unless ``indices``)."""
    device = device or next(model.buffers()).device
    indices = list(range(len(dataset))) if indices is None else list(indices)
    valid = model.valid.cpu().numpy() & dataset.sector
    acc = MetricAccumulator(dataset.grid)
    spread = LogitSpread(valid)
    rows: list[dict[str, Any]] = []
    examples, wanted = [], set(example_indices)
    position = 0
    for batch, probs in predict_batches(model, dataset, indices, batch_size, device, num_workers, amp):
        spread.update(probs)
        for b in range(len(probs)):
            occupied = batch["occupied"][b].numpy()
            target = encode_cells(occupied, batch["observed"][b].numpy())
            row = acc.update(probs[b] > THRESHOLD, target, batch["observed"][b].numpy(),
                             batch["visible"][b].numpy(), valid)
            rows.append({"session": int(batch["session"][b]), "row": int(batch["row"][b]), **row})
            if indices[position] in wanted:
                examples.append((batch["image"][b].permute(1, 2, 0).numpy(), probs[b], target, valid))
            position += 1
    return EvalResult({**acc.summary(), "logit_spread": spread.value()}, rows, examples)


def _identity_columns(dataset: ShardDataset, rows: list[dict[str, Any]]) -> None:
    """Add scene, frame index and RGB stamp from each session's frame index (in place)."""
    by_session = {info.session: k for k, info in enumerate(dataset.sessions)}
    for row in rows:
        index = dataset.reader(by_session[row["session"]]).index
        r = row["row"]
        row["scene"] = index.column("scene")[r].as_py()
        row["frame"] = int(index.column("frame_index")[r].as_py())
        row["stamp_ns"] = int(index.column("stamp_ns")[r].as_py())


@dataclass(frozen=True, kw_only=True)
class EvalReport:
    """What ``aquabev eval`` writes to ``metrics.json`` (and what the benchmark reads back)."""

    checkpoint: str
    config: str
    variant: str
    label: str
    sessions: list[int]
    threshold: float
    epoch: int | None
    metrics: dict[str, float]  # MetricAccumulator.summary() plus logit_spread
    definitions: str  # the metric definitions (aquabev.metrics' docstring)
    shuffle: dict[str, Any] | None = None  # the image-shuffle test (``shuffle_summary``)

    def to_dict(self) -> dict[str, Any]:
        return json_safe(asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EvalReport:
        nan = lambda d: {k: float("nan") if v is None else v for k, v in d.items()}  # noqa: E731
        shuffle = data.get("shuffle")
        return cls(**{**data, "metrics": nan(data["metrics"]), "shuffle": None if shuffle is None else nan(shuffle)})


SHUFFLE_KEYS = ("visible_iou", "observed_iou", "logit_spread")


def shuffle_summary(normal: dict[str, float], shuffled: dict[str, float], pairing: str) -> dict[str, Any]:
    """The shuffled run's Visible / Observed IoU and logit spread, and the IoU drops
    (normal - shuffled: positive when the model needs its own image)."""
    out: dict[str, Any] = {"pairing": pairing, **{key: shuffled[key] for key in SHUFFLE_KEYS}}
    for key in ("visible_iou", "observed_iou"):
        out[f"{key}_drop"] = normal[key] - shuffled[key]
    return out


def evaluate_shuffled(model: BevModel, dataset: ShardDataset, normal: dict[str, float], batch_size: int,
                      device: torch.device, num_workers: int, amp: bool) -> dict[str, Any]:
    """The image-shuffle test of ``aquabev.shuffle`` on all of ``dataset``."""
    from .shuffle import HALF_SESSION, ImageSwapDataset, dataset_partners

    partners, pairing = dataset_partners(dataset)
    if pairing == HALF_SESSION:
        log.warning("image-shuffle test: a session has one scene; its frames get the frame half the session away")
    swapped = ImageSwapDataset(dataset, partners)
    result = evaluate_model(model, swapped, None, batch_size, device, num_workers, amp)  # type: ignore[arg-type]
    return shuffle_summary(normal, result.summary, pairing)


def evaluate(checkpoint: Path, shards: Path, sessions: Sequence[int] | None, out: Path,
             device: str | None = None, batch_size: int | None = None, num_workers: int = 2,
             figure_frames: int = 6, shuffle_images: bool = False) -> EvalReport:
    """Evaluate a checkpoint on ``sessions`` (default: the config's test sessions); write
    ``out/metrics.json``, ``frames.parquet``, ``table.md``, ``table.tex``, ``qualitative.png``.
    ``shuffle_images`` adds the image-shuffle test to ``metrics.json``."""
    dev = pick_device(device)
    model, cfg, payload = load_model(checkpoint, dev)
    sessions = tuple(sessions or cfg.data.test_sessions)
    dataset = ShardDataset(shards, sessions, cfg.data.image_size)
    examples = np.linspace(0, len(dataset) - 1, min(figure_frames, len(dataset))).astype(int).tolist()
    result = evaluate_model(model, dataset, None, batch_size or cfg.train.eval_batch_size, dev,
                            num_workers, cfg.train.amp, examples)
    out.mkdir(parents=True, exist_ok=True)
    _identity_columns(dataset, result.rows)
    pq.write_table(pa.Table.from_pylist(result.rows), out / "frames.parquet", compression="zstd")
    label = VARIANTS[cfg.model.variant].label
    shuffle = evaluate_shuffled(model, dataset, result.summary, batch_size or cfg.train.eval_batch_size, dev,
                                num_workers, cfg.train.amp) if shuffle_images else None
    report = EvalReport(checkpoint=str(checkpoint), config=cfg.name, variant=cfg.model.variant,
                        label=label, sessions=list(sessions), threshold=THRESHOLD,
                        epoch=payload.get("epoch"), metrics=result.summary,
                        definitions=metrics_mod.__doc__ or "", shuffle=shuffle)
    (out / "metrics.json").write_text(json.dumps(report.to_dict(), indent=2) + "\n")
    markdown, latex = results_table([(label, {k: [v] for k, v in result.summary.items()})])
    (out / "table.md").write_text(markdown)
    (out / "table.tex").write_text(latex)
    if result.examples:
        from .figures import qualitative_figure

        qualitative_figure(result.examples, dataset.grid, out / "qualitative.png")
    return report
