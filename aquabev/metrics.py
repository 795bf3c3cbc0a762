"""Evaluation metrics of the paper's protocol (Sec. 4), accumulated over a dataset.

Inputs per frame, all ``(X, Y)``: the predicted occupancy (probability > 0.5), the three-state
target grid (0 unknown, 1 free, 2 occupied), the observation mask M, the camera-visible mask V
and the sector validity mask S. Every region below is intersected with S.

- **Visible IoU**: region V. Target positive = occupied; unknown cells are target-negative,
  so a prediction in an unknown cell is a false positive.
- **Observed IoU**: region V and M (occupied or observed-free cells of the visible region);
  unknown cells are excluded entirely.
- **Near / Mid / Far IoU**: region V intersected with the forward-distance band of the cell
  centre, x in [0.5, 3), [3, 6), [6, 10) m; unknown cells count as in Visible IoU.
  **Range Macro** is their unweighted mean.
- **bF1@2**: boundary cells (occupied cells with a 4-neighbour that is not occupied) of the
  prediction and the target inside V; a boundary cell matches if a boundary cell of the other
  map lies within 2 cells (Euclidean). Precision and recall are summed over the dataset.
- **Chamfer** (metres): per frame, the symmetric mean nearest-boundary distance
  ``(mean_p d(p, T) + mean_t d(t, P)) / 2``; averaged over the frames where both boundaries
  are non-empty (the count is reported as ``chamfer_frames``).

IoUs are **dataset-summed**: TP, FP and FN are summed over all frames, then
``TP / (TP + FP + FN)``. Frame-averaged IoUs (mean over frames whose union is non-empty) are
reported too, under ``<name>_frame_mean``. An IoU whose union is empty is NaN (JSON null).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage

from uscenes_tools.config import GridConfig
from uscenes_tools.targets_format import OCCUPIED

THRESHOLD = 0.5  # the paper's protocol: a cell is predicted occupied when p > 0.5
FORWARD_BANDS: dict[str, tuple[float, float]] = {"near": (0.5, 3.0), "mid": (3.0, 6.0), "far": (6.0, 10.0)}
REGIONS = ("visible", "observed", "near", "mid", "far")
BOUNDARY_TOLERANCE_CELLS = 2.0
_FOUR_NEIGHBOURS = ndimage.generate_binary_structure(2, 1)


def band_masks(grid: GridConfig) -> dict[str, np.ndarray]:
    """``(X, Y)`` bool per forward-distance band, by cell-centre x."""
    nx, ny = grid.shape
    x = grid.x_min + (np.arange(nx) + 0.5) * grid.resolution
    return {name: np.repeat(((x >= lo) & (x < hi))[:, None], ny, axis=1)
            for name, (lo, hi) in FORWARD_BANDS.items()}


def frame_regions(observed: np.ndarray, visible: np.ndarray, valid: np.ndarray,
                  bands: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The evaluation region of every metric for one frame (``(X, Y)`` bool each)."""
    vis = visible & valid
    regions = {"visible": vis, "observed": vis & observed}
    regions.update({name: vis & band for name, band in bands.items()})
    return regions


def confusion(pred: np.ndarray, occupied: np.ndarray, region: np.ndarray) -> tuple[int, int, int]:
    """(TP, FP, FN) of ``pred`` against ``occupied`` inside ``region`` (all ``(X, Y)`` bool)."""
    p, t = pred & region, occupied & region
    tp = int(np.count_nonzero(p & t))
    return tp, int(np.count_nonzero(p)) - tp, int(np.count_nonzero(t)) - tp


def iou(tp: int, fp: int, fn: int) -> float:
    union = tp + fp + fn
    return tp / union if union else math.nan


def boundary(mask: np.ndarray) -> np.ndarray:
    """Occupied cells with at least one 4-neighbour that is not occupied (grid edge counts
    as not occupied)."""
    interior = ndimage.binary_erosion(mask, structure=_FOUR_NEIGHBOURS, border_value=0)
    return mask & ~interior


def distance_to(cells: np.ndarray) -> np.ndarray:
    """Euclidean distance in cells from every cell to the nearest True of ``cells`` (inf if none)."""
    if not cells.any():
        return np.full(cells.shape, np.inf)
    return ndimage.distance_transform_edt(~cells)


@dataclass(frozen=True)
class BoundaryStats:
    pred_cells: int
    pred_matched: int
    target_cells: int
    target_matched: int
    chamfer_cells: float  # NaN unless both boundaries are non-empty


def boundary_stats(pred: np.ndarray, occupied: np.ndarray, region: np.ndarray) -> BoundaryStats:
    """Boundary matching at ``BOUNDARY_TOLERANCE_CELLS`` and Chamfer distance, in cells."""
    bp, bt = boundary(pred & region), boundary(occupied & region)
    d_to_target, d_to_pred = distance_to(bt), distance_to(bp)
    chamfer = math.nan
    if bp.any() and bt.any():
        chamfer = 0.5 * (float(d_to_target[bp].mean()) + float(d_to_pred[bt].mean()))
    return BoundaryStats(
        pred_cells=int(bp.sum()), pred_matched=int((d_to_target[bp] <= BOUNDARY_TOLERANCE_CELLS).sum()),
        target_cells=int(bt.sum()), target_matched=int((d_to_pred[bt] <= BOUNDARY_TOLERANCE_CELLS).sum()),
        chamfer_cells=chamfer,
    )


def f1(matched_pred: int, pred: int, matched_target: int, target: int) -> float:
    """Boundary F1 from summed counts; 0 when one side has boundary cells and the other none,
    NaN when neither has any."""
    if pred == 0 and target == 0:
        return math.nan
    precision = matched_pred / pred if pred else 0.0
    recall = matched_target / target if target else 0.0
    return 2 * precision * recall / (precision + recall) if precision + recall else 0.0


@dataclass
class MetricAccumulator:
    """Dataset-level accumulation; ``update`` returns the frame's own metrics (one row)."""

    grid: GridConfig
    counts: dict[str, np.ndarray] = field(default_factory=lambda: {r: np.zeros(3, np.int64) for r in REGIONS})
    boundary_counts: np.ndarray = field(default_factory=lambda: np.zeros(4, np.int64))
    chamfers: list[float] = field(default_factory=list)
    frame_ious: dict[str, list[float]] = field(default_factory=lambda: {r: [] for r in REGIONS})
    frames: int = 0

    def __post_init__(self) -> None:
        self._bands = band_masks(self.grid)

    def update(self, pred: np.ndarray, target: np.ndarray, observed: np.ndarray,
               visible: np.ndarray, valid: np.ndarray) -> dict[str, float]:
        """One frame: ``pred`` bool, ``target`` uint8 three-state, masks bool, all ``(X, Y)``."""
        occupied = target == OCCUPIED
        regions = frame_regions(observed, visible, valid, self._bands)
        row: dict[str, float] = {}
        for name, region in regions.items():
            tp, fp, fn = confusion(pred, occupied, region)
            self.counts[name] += (tp, fp, fn)
            row.update({f"{name}_tp": tp, f"{name}_fp": fp, f"{name}_fn": fn, f"{name}_iou": iou(tp, fp, fn)})
            self.frame_ious[name].append(row[f"{name}_iou"])
        stats = boundary_stats(pred, occupied, regions["visible"])
        self.boundary_counts += (stats.pred_matched, stats.pred_cells, stats.target_matched, stats.target_cells)
        self.chamfers.append(stats.chamfer_cells * self.grid.resolution)
        row["bf1"] = f1(stats.pred_matched, stats.pred_cells, stats.target_matched, stats.target_cells)
        row["chamfer_m"] = self.chamfers[-1]
        self.frames += 1
        return row

    def summary(self) -> dict[str, float]:
        """Dataset metrics: IoUs in [0, 1], Chamfer in metres (see the module docstring)."""
        out: dict[str, float] = {f"{name}_iou": iou(*map(int, c)) for name, c in self.counts.items()}
        out["range_macro"] = float(np.mean([out[f"{b}_iou"] for b in FORWARD_BANDS]))
        out["bf1"] = f1(*map(int, self.boundary_counts))
        chamfers = np.array([c for c in self.chamfers if not math.isnan(c)])
        out["chamfer_m"] = float(chamfers.mean()) if chamfers.size else math.nan
        out["chamfer_frames"] = int(chamfers.size)
        for name, values in self.frame_ious.items():
            finite = [v for v in values if not math.isnan(v)]
            out[f"{name}_iou_frame_mean"] = float(np.mean(finite)) if finite else math.nan
        out["frames"] = self.frames
        return out


class LogitSpread:
    """How much a model's output depends on the image: the standard deviation over frames of
    each valid cell's logit, averaged over the cells. 0 for the prior (one map for every
    frame); a model that only learned a calibrated map scores near 0 too, whatever its IoU."""

    def __init__(self, valid: np.ndarray) -> None:
        self.valid, self.count = valid, 0
        self.reference: np.ndarray | None = None  # the first frame's logits (a shift: see update)
        self.total = np.zeros(int(valid.sum()))
        self.squares = np.zeros(int(valid.sum()))

    def update(self, probs: np.ndarray) -> None:
        """Add frames ``(B, X, Y)``. Summed frame by frame, so the value does not depend on how
        the frames were batched (``aquabev score`` reads other batches than ``eval``), and
        shifted by the first frame's logits, so that a model whose logits never change (the
        prior) gets exactly 0 and long sums lose no precision."""
        p = np.clip(probs[:, self.valid].astype(np.float64), 1e-6, 1 - 1e-6)
        logits = np.log(p) - np.log1p(-p)
        if self.reference is None and len(logits):
            self.reference = logits[0].copy()
        self.count += len(logits)
        for frame in logits:
            shifted = frame - self.reference
            self.total += shifted
            self.squares += shifted ** 2

    def value(self) -> float:
        if self.count == 0:
            return math.nan
        mean = self.total / self.count
        return float(np.sqrt(np.maximum(self.squares / self.count - mean ** 2, 0.0)).mean())


def json_safe(value: Any) -> Any:
    """NaN -> None (JSON null), recursively; numpy scalars -> Python."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and math.isnan(value):
        return None
    return value
