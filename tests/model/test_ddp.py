"""Distributed training: each line printed once, and no gradient-layout copy in DDP's reducer."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

from aquabev.model.decoders import AngularInteraction, ChannelNorm


def test_channel_norm_returns_a_contiguous_tensor() -> None:
    out = ChannelNorm(8)(torch.randn(2, 8, 5, 6))
    assert out.is_contiguous()


def test_depthwise_azimuth_weight_gradient_has_the_parameters_strides() -> None:
    """DDP warns "grad strides do not match bucket view strides" (and copies every step) when a
    channels-last input gives the (C, 1, 3, 1) depthwise weight a gradient of other strides."""
    block = AngularInteraction(8)
    block(torch.randn(2, 8, 6, 7)).sum().backward()
    weight: nn.Parameter = block.along_azimuth.weight
    assert weight.grad is not None and weight.grad.stride() == weight.stride()


@pytest.mark.slow
def test_torchrun_two_ranks_print_each_line_once(shard_root: Path, tmp_path: Path) -> None:
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
               "-m", "aquabev.cli", "-v", "train", "--shards", str(shard_root), "--config", "tiny",
               "--out", str(tmp_path / "run"), "--device", "cpu", "--no-progress",
               "--set", 'model.encoder="resnet10t"', "--set", "model.embed_dim=16", "--set", "model.num_heads=2",
               "--set", "model.num_cross_layers=1", "--set", "data.image_height=32", "--set", "data.image_width=48",
               "--set", "data.num_workers=0", "--set", "train.batch_size=2", "--set", "train.epochs=1",
               "--set", "train.max_steps_per_epoch=2", "--set", "data.train_sessions=[2, 3]"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("best checkpoint:") == 1, done.stdout
    assert done.stderr.count("epoch 1: loss") == 1, done.stderr[-3000:]
    assert "Grad strides do not match" not in done.stderr, done.stderr[-3000:]
