"""Model speed on CPU: training samples/s (forward + masked BCE + backward + AdamW step) and
inference ms per frame (batch 1, no grad), for bundled configs at their own input size.

Inputs are random (speed does not depend on the pixels); the BEV grid is the default 100 x 150,
the camera the demo rig's kind (``aquabev.geometry.pinhole_camera``).
One warm-up step is excluded. Wall clock and process CPU time are both printed: on a machine
shared with other work the wall clock also counts time given to others.

    .venv/bin/python benchmarks/bench_model.py [--configs tiny,paper] [--train-batch 0] [--steps 5]
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from aquabev.config import load_config
from aquabev.geometry import synthetic_geometry
from aquabev.hparams import AquaBEVParams
from aquabev.model.registry import build_model
from aquabev.train import make_optimizer
from uscenes_tools.config import GridConfig, PolarConfig


def timed(fn, repeats: int) -> tuple[float, float]:
    """(wall s, process CPU s) per call, after one warm-up call."""
    fn()
    w0, c0 = time.perf_counter(), time.process_time()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - w0) / repeats, (time.process_time() - c0) / repeats


def bench(name: str, train_batch: int, steps: int) -> str:
    cfg = load_config(name)
    grid = GridConfig()
    model = build_model(cfg.model, grid, PolarConfig(), cfg.data.image_size)
    params = sum(p.numel() for p in model.parameters()) / 1e6
    batch = train_batch or cfg.train.batch_size
    images = torch.rand(batch, 3, *cfg.data.image_size) * 255
    target = (torch.rand(batch, *grid.shape) > 0.95).float()
    weight = (torch.rand(batch, *grid.shape) > 0.5).float()
    geometry = synthetic_geometry(batch, cfg.data.image_size)
    optimizer = make_optimizer(model, cfg)

    def train_step() -> None:
        model.train()
        loss = model.loss(model(images, geometry), target, weight)["loss"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    train_wall, train_cpu = timed(train_step, steps)
    model.eval()
    one, one_geometry = images[:1], geometry.index(slice(0, 1))
    with torch.inference_mode():
        infer_wall, infer_cpu = timed(lambda: model(one, one_geometry), max(steps, 10))
    queries = cfg.model.params
    polar = f", polar {queries.num_azimuth}x{queries.num_range}" if isinstance(queries, AquaBEVParams) else ""
    return (f"{name}: {cfg.model.variant}, {cfg.model.encoder}, C={cfg.model.embed_dim}{polar}, "
            f"input {cfg.data.image_height}x{cfg.data.image_width}, {params:.1f}M params | "
            f"train batch {batch}: {batch / train_wall:.1f} samples/s ({train_wall:.2f} s/step wall, "
            f"{train_cpu:.2f} s CPU) | inference batch 1: {1e3 * infer_wall:.0f} ms/frame wall "
            f"({1e3 * infer_cpu:.0f} ms CPU)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", default="tiny,paper")
    parser.add_argument("--train-batch", type=int, default=0, help="0: the config's batch size")
    parser.add_argument("--steps", type=int, default=5)
    args = parser.parse_args()
    for name in args.configs.split(","):
        print(bench(name.strip(), args.train_batch, args.steps), flush=True)
    load = os.getloadavg()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; load average "
          f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} CPUs")


if __name__ == "__main__":
    main()
