"""Score any model's predictions (``aquabev.predictions_format``) against a session's targets,
with the metrics of ``aquabev eval``: the paper's protocol for a model that is not ours.

The predictions must be of the targets' frames, on the targets' grid. Each targets row is
matched by (scene, frame index) and its stamp checked; the first mismatch is refused in one
line. The region scored is eval's: the predictions' ``valid`` cells (the sector when absent)
inside the targets' sector. Frames are scored in the targets' order, so ``predict --shards``
followed by ``score`` reproduces ``eval`` metric for metric (tests/model/test_score.py).

``score`` writes ``metrics.json`` (``ScoreReport``) and ``frames.parquet`` into its output
directory, as ``eval`` does.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from uscenes_tools.errors import FormatError
from uscenes_tools.store import TargetsReader
from uscenes_tools.targets_format import OCCUPIED, encode_cells

from . import metrics as metrics_mod
from .metrics import LogitSpread, MetricAccumulator, json_safe
from .predictions_format import THRESHOLD, Predictions


@dataclass(frozen=True, kw_only=True)
class ScoreReport:
    """What ``aquabev score`` writes to ``metrics.json``: ``metrics`` has eval's keys."""

    predictions: str
    producer: dict[str, Any]
    sessions: list[int]
    threshold: float
    metrics: dict[str, float | None]
    notes: list[str] = field(default_factory=list)
    definitions: str = ""

    def to_dict(self) -> dict[str, Any]:
        return json_safe(asdict(self))


def match_rows(predictions: Predictions, targets: TargetsReader, allow_missing: bool) -> tuple[np.ndarray, int]:
    """For every targets row, the predictions row of the same frame (-1: missing), and how many
    are missing. Refuses predictions of another frame, scene or stamp, naming the first."""
    where = predictions.path
    if predictions.header.session != targets.session:
        raise FormatError(f"{where}: predictions of session {predictions.header.session}, "
                          f"the targets in {targets.path} are session {targets.session}")
    scenes = predictions.header.scenes
    by_frame: dict[tuple[str, int], int] = {}
    for row, (s, f) in enumerate(zip(predictions.scene_index.tolist(), predictions.frame_index.tolist(), strict=True)):
        if not 0 <= s < len(scenes):
            raise FormatError(f"{where}: row {row} has scene_index {s}; attrs.scenes has {len(scenes)} scenes")
        key = (scenes[s], f)
        if key in by_frame:
            raise FormatError(f"{where}: rows {by_frame[key]} and {row} are both scene {key[0]!r} frame {f}")
        by_frame[key] = row
    target_scenes = targets.scenes
    rows = np.full(len(targets), -1, dtype=np.int64)
    for i, (s, f, stamp) in enumerate(zip(targets.scene_index.tolist(), targets.frame_index.tolist(),
                                          targets.stamp_ns.tolist(), strict=True)):
        row = by_frame.pop((target_scenes[s], f), -1)
        if row >= 0 and int(predictions.stamp_ns[row]) != stamp:
            raise FormatError(f"{where}: row {row} (scene {target_scenes[s]!r} frame {f}) has stamp_ns "
                              f"{int(predictions.stamp_ns[row])}, the targets' frame has {stamp}")
        rows[i] = row
    if by_frame:
        (scene, f), row = next(iter(by_frame.items()))
        raise FormatError(f"{where}: row {row} is scene {scene!r} frame {f}, which the targets of "
                          f"{targets.path} do not have ({len(by_frame)} such row(s))")
    missing = int((rows < 0).sum())
    if missing and not allow_missing:
        first = int(np.flatnonzero(rows < 0)[0])
        raise FormatError(f"{where}: {missing} of {len(targets)} target frames have no prediction, the first "
                          f"scene {target_scenes[int(targets.scene_index[first])]!r} frame "
                          f"{int(targets.frame_index[first])}; pass --allow-missing to score them as all-free")
    return rows, missing


def check_grid(predictions: Predictions, targets: TargetsReader) -> None:
    ours, theirs = predictions.header.grid, targets.grid
    if (ours.resolution, ours.x_min, ours.x_max, ours.y_min, ours.y_max) != \
            (theirs.resolution, theirs.x_min, theirs.x_max, theirs.y_min, theirs.y_max):
        raise FormatError(f"{predictions.path}: attrs.grid {predictions.header.attrs()['grid']} differs from the "
                          f"targets' grid (resolution {theirs.resolution}, x {theirs.x_min}..{theirs.x_max}, "
                          f"y {theirs.y_min}..{theirs.y_max})")


def score(predictions_path: Path, session_dir: Path, out: Path | None = None,
          allow_missing: bool = False) -> ScoreReport:
    """Metrics of the predictions at ``predictions_path`` against the targets in ``session_dir``."""
    predictions = Predictions.open(predictions_path)
    targets = TargetsReader(session_dir)
    check_grid(predictions, targets)
    rows, missing = match_rows(predictions, targets, allow_missing)
    sector = targets.sector
    valid = sector if predictions.valid is None else predictions.valid & sector
    acc = MetricAccumulator(targets.grid)
    binary = predictions.header.encoding == "binary"
    spread = None if binary else LogitSpread(valid)
    frame_rows: list[dict[str, Any]] = []
    nx, ny = targets.grid.shape
    for start, stop in targets.shard_ranges():
        block = targets.read_block(start, stop)
        decided, probs = _predictions_for(predictions, rows[start:stop], (nx, ny))
        if spread is not None:
            spread.update(probs)
        for k in range(stop - start):
            observed = block.observed[k]
            # As eval builds it (aquabev.data's loader yields occupied and observed).
            target = encode_cells(block.grid[k] == OCCUPIED, observed)
            row = acc.update(decided[k], target, observed, block.visible[k], valid)
            frame_rows.append({"session": targets.session, "row": start + k, **row,
                               "scene": targets.scenes[int(block.scene_index[k])],
                               "frame": int(block.frame_index[k]), "stamp_ns": int(block.stamp_ns[k]),
                               "predicted": bool(rows[start + k] >= 0)})
    notes = []
    if missing:
        notes.append(f"{missing} of {len(targets)} frames have no prediction: scored as all-free")
    if binary:
        notes.append("binary predictions hold no probabilities: logit_spread is null")
    summary: dict[str, float | None] = {**acc.summary(), "logit_spread": None if spread is None else spread.value()}
    report = ScoreReport(predictions=str(predictions_path), producer=dict(predictions.header.producer or {}),
                         sessions=[targets.session], threshold=THRESHOLD, metrics=summary, notes=notes,
                         definitions=metrics_mod.__doc__ or "")
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(frame_rows), out / "frames.parquet", compression="zstd")
        (out / "metrics.json").write_text(json.dumps(report.to_dict(), indent=2) + "\n")
    return report


def _predictions_for(predictions: Predictions, rows: np.ndarray, shape: tuple[int, int]
                     ) -> tuple[np.ndarray, np.ndarray | None]:
    """Decisions (and probabilities) of the predictions rows ``rows`` (-1: all-free)."""
    decided = np.zeros((len(rows), *shape), dtype=bool)
    probs = None if predictions.header.encoding == "binary" else np.zeros((len(rows), *shape), np.float32)
    present = np.flatnonzero(rows >= 0)
    if len(present):
        lo, hi = int(rows[present].min()), int(rows[present].max()) + 1
        decided_all = predictions.decisions_of(lo, hi)  # one read of the span (rows are in order)
        decided[present] = decided_all[rows[present] - lo]
        if probs is not None:
            probs[present] = predictions.probabilities_of(lo, hi)[rows[present] - lo]
    return decided, probs
