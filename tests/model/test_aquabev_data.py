"""Dataset over real shards (written by uscenes_tools.store): contents, BEV flip, MixUp,
block sampling, loader workers and format checks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from aquabev.data import (
    BlockShuffleSampler,
    ShardDataset,
    TrainBatch,
    check_flip_symmetric,
    decode_resized,
    mixup,
    to_train_batch,
)
from uscenes_tools import store
from uscenes_tools.config import GridConfig
from uscenes_tools.errors import ConfigError, FormatError

SIZE = (24, 40)


def test_samples_match_the_store(shard_root: Path) -> None:
    ds = ShardDataset(shard_root, [2, 4], SIZE)
    reader = store.TargetsReader(shard_root / "session_04")
    assert len(ds) == 12 + 10 and ds.grid == reader.grid
    k = 12 + 7  # session 4, row 7
    sample = ds[k]
    grid, observed, visible = reader.targets(7)
    assert int(sample["session"]) == 4 and int(sample["row"]) == 7
    np.testing.assert_array_equal(sample["occupied"].numpy(), grid == 2)
    np.testing.assert_array_equal(sample["observed"].numpy(), observed)
    np.testing.assert_array_equal(sample["visible"].numpy(), visible)
    expected = decode_resized(*reader.rgb(7), 80, 48, SIZE)
    np.testing.assert_array_equal(sample["image"].permute(1, 2, 0).numpy(), expected)
    batch = ds.__getitems__([13, 3, 12, 2, 4])  # two runs in two sessions, out of order
    assert [(int(s["session"]), int(s["row"])) for s in batch] == [(4, 1), (2, 3), (4, 0), (2, 2), (2, 4)]


def _column_centroid(image: np.ndarray) -> float:
    """Image column of the bright disc."""
    bright = image.astype(int).sum(axis=2) > 400
    return float(np.nonzero(bright)[1].mean())


def test_bev_flip_mirrors_image_targets_and_masks_together(shard_root: Path) -> None:
    plain = ShardDataset(shard_root, [3], SIZE)
    flipped = ShardDataset(shard_root, [3], SIZE, flip_prob=1.0)
    for i in range(len(plain)):
        a, b = plain[i], flipped[i]
        torch.testing.assert_close(b["image"], a["image"].flip(-1))
        for key in ("occupied", "observed", "visible"):
            torch.testing.assert_close(b[key], a[key].flip(-1))
        # Semantics: a disc on the left of the image is an obstacle at y > 0 (large j) in the
        # BEV, and both swap sides together.
        image_left = _column_centroid(a["image"].permute(1, 2, 0).numpy()) < SIZE[1] / 2
        bev_left = float(np.nonzero(a["occupied"].numpy())[1].mean()) > a["occupied"].shape[1] / 2
        assert image_left == bev_left
        flipped_left = _column_centroid(b["image"].permute(1, 2, 0).numpy()) < SIZE[1] / 2
        assert flipped_left != image_left


def test_flip_needs_a_symmetric_grid() -> None:
    check_flip_symmetric(GridConfig())
    with pytest.raises(ConfigError, match="symmetric"):
        check_flip_symmetric(GridConfig(y_min=-5.0, y_max=7.5))


def test_mixup_mixes_images_targets_and_masks_consistently(shard_root: Path) -> None:
    ds = ShardDataset(shard_root, [2], SIZE)
    batch = to_train_batch(torch.utils.data.default_collate(ds.__getitems__([0, 1, 2, 3])), torch.device("cpu"))
    lam, partner = 0.3, torch.tensor([2, 3, 0, 1])
    mixed = mixup(batch, lam, partner)
    torch.testing.assert_close(mixed.images, lam * batch.images + (1 - lam) * batch.images[partner])
    torch.testing.assert_close(mixed.weight, lam * batch.weight + (1 - lam) * batch.weight[partner])
    torch.testing.assert_close(mixed.visible, lam * batch.visible + (1 - lam) * batch.visible[partner])
    # The mixed loss equals the mix of the two frames' masked losses, cell by cell.
    logits = torch.randn_like(batch.target)
    bce = lambda t: F.binary_cross_entropy_with_logits(logits, t, reduction="none")  # noqa: E731
    expected = lam * batch.weight * bce(batch.target) + (1 - lam) * batch.weight[partner] * bce(batch.target[partner])
    torch.testing.assert_close(mixed.weight * bce(mixed.target), expected)
    assert float(mixed.target.min()) >= 0 and float(mixed.target.max()) <= 1
    identity = mixup(batch, 1.0, partner)
    torch.testing.assert_close(identity.target, batch.target * (batch.weight > 0))
    assert isinstance(identity, TrainBatch)


def test_block_sampler_covers_every_frame_once_in_runs() -> None:
    offsets = [0, 10, 25]
    sampler = BlockShuffleSampler(offsets, batch_size=4, block_size=3, seed=1)
    batches = list(sampler)
    assert len(batches) == len(sampler) == 25 // 4
    flat = [i for b in batches for i in b]
    assert len(set(flat)) == len(flat)
    blocks = {tuple(range(lo, hi)) for lo, hi in sampler.blocks}
    assert all(hi <= 10 or lo >= 10 for lo, hi in sampler.blocks)  # never across sessions
    assert blocks and max(len(b) for b in blocks) == 3
    sampler.set_epoch(1)
    assert list(sampler) != batches
    ranks = [BlockShuffleSampler(offsets, 4, 3, seed=1, rank=r, world_size=2) for r in (0, 1)]
    shares = [set(i for b in s for i in b) for s in ranks]
    assert not shares[0] & shares[1] and len(ranks[0]) == len(ranks[1]) == 3


def test_loader_workers_open_their_own_stores(shard_root: Path) -> None:
    ds = ShardDataset(shard_root, [2, 3], SIZE, flip_prob=0.5)
    loader = DataLoader(ds, batch_sampler=BlockShuffleSampler(ds.offsets, 6, 3, seed=0), num_workers=2)
    batches = list(loader)
    seen = [(int(s), int(r)) for b in batches for s, r in zip(b["session"], b["row"], strict=True)]
    assert len(seen) == 24 and len(set(seen)) == 24
    assert batches[0]["image"].shape == (6, 3, *SIZE) and batches[0]["image"].dtype == torch.uint8


def test_missing_and_foreign_sessions_are_refused(shard_root: Path, tmp_path: Path) -> None:
    with pytest.raises(FormatError, match="build-targets --session 5"):
        ShardDataset(tmp_path, [5], SIZE)
    bad = tmp_path / "session_05"
    bad.mkdir()
    (bad / store.ZARR_NAME).mkdir()
    (bad / store.SUCCESS_NAME).write_text(json.dumps({}))
    with pytest.raises(FormatError):
        ShardDataset(tmp_path, [5], SIZE)


def test_decode_resized_scales_large_jpegs() -> None:
    import cv2

    image = np.zeros((480, 640, 3), np.uint8)
    image[:, :320] = (255, 0, 0)  # left half red (RGB)
    data = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))[1].tobytes()
    out = decode_resized(data, "jpeg", 640, 480, (96, 160))
    assert out.shape == (96, 160, 3)
    assert out[:, :70, 0].mean() > 200 and out[:, 90:, 0].mean() < 50


def test_photometric_jitter_changes_only_the_pixels(shard_root: Path) -> None:
    from aquabev.data import photometric_jitter

    ds = ShardDataset(shard_root, [2], SIZE)
    images = torch.stack([ds[i]["image"] for i in range(4)]).float()
    out = photometric_jitter(images, 1.0, torch.Generator().manual_seed(0))
    assert out.shape == images.shape and float(out.min()) >= 0 and float(out.max()) <= 255
    assert (out - images).abs().mean() > 1.0
    again = photometric_jitter(images, 1.0, torch.Generator().manual_seed(0))
    torch.testing.assert_close(out, again)  # reproducible from the generator
    assert photometric_jitter(images, 0.0, torch.Generator()) is images


def test_lamp_light_is_a_bright_spot_over_a_bounded_floor() -> None:
    from aquabev.data import lamp_light

    gen = torch.Generator().manual_seed(0)
    light = lamp_light(64, (24, 40), 1.0, lambda *shape: torch.rand(*shape, generator=gen))
    assert light.shape == (64, 1, 24, 40)
    assert float(light.amax(dim=(2, 3)).min()) == pytest.approx(1.0)
    assert float(light.min()) >= 0.2 - 1e-6  # the floor is at least 1 - 0.8 strength
    assert float((light.amax(dim=(2, 3)) - light.amin(dim=(2, 3))).max()) > 0.5  # some are uneven
