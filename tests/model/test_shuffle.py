"""The image-shuffle test: frames get an image of another scene (never their own scene's), the
targets stay theirs, the prior loses nothing, and ``aquabev eval --shuffle-images`` writes it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from test_aquabev_train import TINY

from aquabev.cli import main
from aquabev.data import ShardDataset
from aquabev.shuffle import (
    HALF_SESSION,
    ImageSwapDataset,
    dataset_partners,
    other_scene_partners,
    shuffle_partners,
)
from uscenes_tools.errors import ConfigError


def test_partners_come_from_the_next_scene_at_the_same_relative_position() -> None:
    scenes = ["a"] * 4 + ["b"] * 2 + ["c"] * 3
    partners = other_scene_partners(scenes)
    assert partners.tolist() == [4, 4, 5, 5, 6, 7, 0, 1, 2]
    labels = np.array(scenes)
    assert (labels[partners] != labels).all()
    with pytest.raises(ConfigError, match="no other scene"):
        other_scene_partners(["a"] * 3)


def test_a_session_of_one_scene_pairs_frames_half_a_session_apart() -> None:
    partners, pairing = shuffle_partners(["a"] * 6)
    assert partners.tolist() == [3, 4, 5, 0, 1, 2] and pairing == HALF_SESSION
    with pytest.raises(ConfigError, match="two frames or more"):
        shuffle_partners(["a"])


def test_swapped_samples_keep_their_targets_and_take_the_partners_image(shard_root: Path) -> None:
    dataset = ShardDataset(shard_root, (4, 5), (32, 48))
    partners, pairing = dataset_partners(dataset)
    assert pairing == HALF_SESSION  # the synthetic sessions have one scene each
    assert partners.tolist() == [5, 6, 7, 8, 9, 0, 1, 2, 3, 4, 15, 16, 17, 18, 19, 10, 11, 12, 13, 14]
    swapped = ImageSwapDataset(dataset, partners)
    got = swapped.__getitems__([0, 1, 13])
    for sample, i in zip(got, [0, 1, 13], strict=True):
        own, other = dataset[i], dataset[int(partners[i])]
        assert torch.equal(sample["image"], other["image"]) and not torch.equal(sample["image"], own["image"])
        for key in ("occupied", "observed", "visible", "session", "row"):
            assert torch.equal(sample[key], own[key])


def test_eval_shuffle_images_writes_the_drop_and_the_prior_loses_nothing(shard_root: Path, tmp_path: Path) -> None:
    run = tmp_path / "prior"
    main(["train", "--shards", str(shard_root), "--config", "prior", "--out", str(run), *TINY,
          "--set", "model.prior.fit_threshold=true"])
    main(["eval", "--checkpoint", str(run / "best.pt"), "--shards", str(shard_root), "--out",
          str(tmp_path / "eval"), "--workers", "0", "--figure-frames", "1", "--shuffle-images"])
    report = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    shuffle = report["shuffle"]
    assert shuffle["pairing"] == HALF_SESSION
    assert shuffle["visible_iou"] == report["metrics"]["visible_iou"] and shuffle["visible_iou_drop"] == 0
    assert shuffle["observed_iou_drop"] == 0
    assert shuffle["logit_spread"] == pytest.approx(0, abs=1e-9) and report["metrics"]["logit_spread"] == pytest.approx(0, abs=1e-9)
