"""Metrics against hand-computed cases (a 10 x 4 grid of 1 m cells, x forward)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aquabev.metrics import MetricAccumulator, band_masks, boundary, boundary_stats, f1
from uscenes_tools.config import GridConfig

GRID = GridConfig(resolution=1.0, x_min=0.0, x_max=10.0, y_min=-2.0, y_max=2.0)  # (10, 4)
SHAPE = GRID.shape
ALL = np.ones(SHAPE, bool)
FREE, OCC, UNK = 1, 2, 0


def test_bands_follow_forward_cell_centres() -> None:
    bands = band_masks(GRID)  # centres x = 0.5, 1.5, ..., 9.5
    assert np.flatnonzero(bands["near"][:, 0]).tolist() == [0, 1, 2]
    assert np.flatnonzero(bands["mid"][:, 0]).tolist() == [3, 4, 5]
    assert np.flatnonzero(bands["far"][:, 0]).tolist() == [6, 7, 8, 9]


def test_visible_counts_unknown_as_false_positive_observed_excludes_it() -> None:
    target = np.full(SHAPE, FREE, np.uint8)
    target[1, 1] = OCC
    target[4, 2] = OCC
    target[7, :] = UNK
    pred = np.zeros(SHAPE, bool)
    pred[1, 1] = True  # TP
    pred[7, 0] = True  # on an unknown cell: FP for Visible, ignored by Observed
    pred[5, 3] = True  # on a free cell: FP for both
    acc = MetricAccumulator(GRID)
    row = acc.update(pred, target, target > 0, ALL, ALL)
    assert (row["visible_tp"], row["visible_fp"], row["visible_fn"]) == (1, 2, 1)
    assert (row["observed_tp"], row["observed_fp"], row["observed_fn"]) == (1, 1, 1)
    assert row["visible_iou"] == pytest.approx(1 / 4) and row["observed_iou"] == pytest.approx(1 / 3)
    assert (row["near_iou"], row["mid_iou"], row["far_iou"]) == (1.0, 0.0, 0.0)
    summary = acc.summary()
    assert summary["range_macro"] == pytest.approx(1 / 3)


def test_regions_are_cut_by_visible_and_valid_masks() -> None:
    target = np.full(SHAPE, FREE, np.uint8)
    target[2, 0] = OCC  # outside the visible wedge: not evaluated anywhere
    target[2, 2] = OCC
    pred = target == OCC
    visible = np.zeros(SHAPE, bool)
    visible[:, 1:] = True
    valid = ALL.copy()
    valid[2, 2] = False  # outside the sector: not evaluated either
    acc = MetricAccumulator(GRID)
    row = acc.update(pred, target, target > 0, visible, valid)
    assert (row["visible_tp"], row["visible_fp"], row["visible_fn"]) == (0, 0, 0)
    assert math.isnan(row["visible_iou"])


def test_empty_prediction_and_empty_target() -> None:
    occupied = np.full(SHAPE, FREE, np.uint8)
    occupied[3, 1] = OCC
    empty_target = np.full(SHAPE, FREE, np.uint8)
    acc = MetricAccumulator(GRID)
    empty_pred = acc.update(np.zeros(SHAPE, bool), occupied, ALL, ALL, ALL)
    assert empty_pred["visible_iou"] == 0.0 and empty_pred["bf1"] == 0.0
    assert math.isnan(empty_pred["chamfer_m"])  # no predicted boundary: Chamfer undefined
    stray = np.zeros(SHAPE, bool)
    stray[8, 3] = True
    spurious = acc.update(stray, empty_target, ALL, ALL, ALL)
    assert spurious["visible_iou"] == 0.0 and spurious["bf1"] == 0.0
    nothing = acc.update(np.zeros(SHAPE, bool), empty_target, ALL, ALL, ALL)
    assert math.isnan(nothing["visible_iou"]) and math.isnan(nothing["bf1"])
    s = acc.summary()
    assert s["visible_iou"] == 0.0  # TP 0, FP 1, FN 1 over the dataset
    assert s["chamfer_frames"] == 0 and math.isnan(s["chamfer_m"])
    assert s["frames"] == 3


def test_dataset_summed_iou_differs_from_frame_mean() -> None:
    target = np.full(SHAPE, FREE, np.uint8)
    target[2, 1] = OCC
    perfect = target == OCC
    loose = perfect.copy()
    loose[5, :3] = True  # 1 TP, 3 FP -> IoU 0.25
    acc = MetricAccumulator(GRID)
    acc.update(perfect, target, ALL, ALL, ALL)
    acc.update(loose, target, ALL, ALL, ALL)
    s = acc.summary()
    assert s["visible_iou"] == pytest.approx(2 / 5)
    assert s["visible_iou_frame_mean"] == pytest.approx((1 + 0.25) / 2)


def test_boundary_f1_tolerance_and_chamfer_in_metres() -> None:
    grid = GridConfig(resolution=0.1, x_min=0.0, x_max=3.0, y_min=-1.5, y_max=1.5)  # (30, 30)
    shape = grid.shape
    target = np.zeros(shape, bool)
    target[10, 5:25] = True  # a wall across, one cell thick: every cell is a boundary cell
    near = np.zeros(shape, bool)
    near[12, 5:25] = True  # 2 cells behind: within tolerance
    far = np.zeros(shape, bool)
    far[13, 5:25] = True  # 3 cells behind: outside
    full = np.ones(shape, bool)
    s_near, s_far = boundary_stats(near, target, full), boundary_stats(far, target, full)
    assert f1(s_near.pred_matched, s_near.pred_cells, s_near.target_matched, s_near.target_cells) == 1.0
    assert f1(s_far.pred_matched, s_far.pred_cells, s_far.target_matched, s_far.target_cells) == 0.0
    assert s_near.chamfer_cells == pytest.approx(2.0) and s_far.chamfer_cells == pytest.approx(3.0)
    acc = MetricAccumulator(grid)
    codes = np.where(target, OCC, FREE).astype(np.uint8)
    row = acc.update(far, codes, full, full, full)
    assert row["chamfer_m"] == pytest.approx(0.3)


def test_boundary_of_a_solid_block_is_its_rim() -> None:
    block = np.zeros((6, 6), bool)
    block[1:5, 1:5] = True
    rim = boundary(block)
    assert rim.sum() == 12 and not rim[2:4, 2:4].any()


def test_logit_spread_is_zero_for_one_map_and_the_std_of_the_logits_otherwise() -> None:
    from aquabev.evaluate import LogitSpread

    valid = np.zeros((3, 4), bool)
    valid[1:, :2] = True
    same = LogitSpread(valid)
    frame = np.random.default_rng(0).uniform(0.1, 0.9, (3, 4)).astype(np.float32)
    for _ in range(3):
        same.update(np.stack([frame, frame]))
    assert same.value() == pytest.approx(0.0, abs=1e-6)
    two = LogitSpread(valid)
    p = 1 / (1 + math.exp(-1.0))  # logit +1 and -1: std 1 in every valid cell
    two.update(np.stack([np.full((3, 4), p), np.full((3, 4), 1 - p)]).astype(np.float32))
    assert two.value() == pytest.approx(1.0, rel=1e-5)
    assert math.isnan(LogitSpread(valid).value())
