"""Loader throughput: training samples/s from shards, as ``aquabev train`` loads them.

``ShardDataset`` + ``BlockShuffleSampler`` + ``DataLoader`` with worker processes: one
``read_block`` per run of consecutive frames, JPEG decoded at reduced size and resized to the
input size, BEV flip on. The first batches (worker start-up) are excluded. Goal: >= 400
samples/s with 2 workers at the tiny input size (64 x 112).

    .venv/bin/python benchmarks/bench_loader.py --shards data/targets [--workers 2] [--size 64x112]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from torch.utils.data import DataLoader

from aquabev.data import BlockShuffleSampler, ShardDataset
from uscenes_tools.sessions import DEFAULT_SPLIT, parse_sessions


def measure(dataset: ShardDataset, workers: int, batch_size: int, block_size: int, warmup: int,
            epochs: int) -> tuple[int, float]:
    """(samples timed, seconds) over ``epochs`` passes, after ``warmup`` batches of the first."""
    sampler = BlockShuffleSampler(dataset.offsets, batch_size, block_size, seed=0)
    loader = DataLoader(dataset, batch_sampler=sampler, num_workers=workers,
                        persistent_workers=workers > 0, prefetch_factor=4 if workers else None)
    samples, t0 = 0, None
    for epoch in range(epochs):
        sampler.set_epoch(epoch)
        for n, batch in enumerate(loader):
            if t0 is None and (epoch > 0 or n >= warmup):
                t0 = time.perf_counter()
            elif t0 is not None:
                samples += len(batch["image"])
    return samples, time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shards", type=Path, default=Path("data/targets"))
    parser.add_argument("--sessions", default=",".join(map(str, DEFAULT_SPLIT["train"])))
    parser.add_argument("--size", default="64x112", help="input HxW (default: the tiny config)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--block-size", type=int, default=8)
    parser.add_argument("--epochs", type=int, default=2)
    args = parser.parse_args()
    h, w = (int(v) for v in args.size.lower().split("x"))
    dataset = ShardDataset(args.shards, parse_sessions(args.sessions), (h, w), flip_prob=0.5)
    samples, seconds = measure(dataset, args.workers, args.batch_size, args.block_size, warmup=3,
                               epochs=args.epochs)
    load = os.getloadavg()
    print(f"{len(dataset)} frames, input {h}x{w}, {args.workers} workers, batch {args.batch_size}, "
          f"block {args.block_size}: {samples / seconds:.0f} samples/s ({samples} samples in {seconds:.1f} s); "
          f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} CPUs")


if __name__ == "__main__":
    main()
