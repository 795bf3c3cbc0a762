"""A projection-based baseline trains under torchrun (DDP, two CPU ranks) on the synthetic
shards: the batch geometry reaches the model through DDP, MixUp pairs equal geometries, every
parameter reaches the loss."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.slow
def test_torchrun_trains_a_projection_baseline(shard_root: Path, tmp_path: Path) -> None:
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
               "-m", "aquabev.cli", "train", "--shards", str(shard_root), "--config", "tiny_monoscene",
               "--out", str(tmp_path / "run"), "--device", "cpu", "--no-progress",
               "--set", 'model.encoder="resnet10t"', "--set", 'model.pretrained="none"', "--set", "model.embed_dim=16", "--set", "model.num_heads=2",
               "--set", "data.image_height=32", "--set", "data.image_width=48", "--set", "data.num_workers=0",
               "--set", "train.batch_size=2", "--set", "train.epochs=1", "--set", "train.max_steps_per_epoch=2",
               "--set", "data.train_sessions=[2, 3]", "--set", "data.mixup_prob=1.0", "--set", "train.val_max_frames=4"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, capture_output=True, text=True, timeout=600, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    assert (tmp_path / "run" / "best.pt").exists()
    assert "Grad strides do not match" not in done.stderr, done.stderr[-3000:]
