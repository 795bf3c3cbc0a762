"""Training: one straight loop (nanoGPT-style) over the shards of the training sessions.

- AdamW (weight decay on every tensor of two or more dimensions), linear warm-up then cosine
  decay, per step.
- BEV flip in the dataset, MixUp per batch in the loop (``aquabev.data.mixup``).
- bfloat16 autocast on CUDA only; CPU runs in float32.
- DDP when launched by ``torchrun`` (``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` in the
  environment): every rank trains on its share of the batches, rank 0 validates and writes.
- After every epoch: validation metrics, ``RUN/last.pt`` (resume point), ``RUN/best.pt`` when
  validation Visible IoU improved, one row in ``RUN/metrics.csv`` and ``RUN/metrics.jsonl``
  (and TensorBoard scalars when ``tensorboard`` is installed).

The ``prior`` variant has nothing to optimise: it is fitted on the training targets in one
pass and saved the same way, so evaluation treats it like any other model.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader
from tqdm import tqdm

from uscenes_tools.errors import ConfigError
from uscenes_tools.files import atomic_output, write_text_atomic
from uscenes_tools.targets_format import OCCUPIED

from .checkpoint import read_checkpoint, save_checkpoint
from .config import ExperimentConfig
from .data import (
    BlockShuffleSampler,
    ShardDataset,
    TrainBatch,
    geometry_partners,
    mixup,
    photometric_jitter,
    strided_subset,
    to_train_batch,
)
from .evaluate import autocast_for, evaluate_model, json_safe, pick_device
from .model.interface import BevModel
from .model.prior import PriorCounts, PriorModel
from .model.registry import build_model
from .water import water_augment

log = logging.getLogger(__name__)

SELECTION_METRIC = "visible_iou"


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def setup_distributed(device_name: str | None) -> tuple[DistInfo, torch.device]:
    """Join the process group when launched by torchrun; pick this rank's device."""
    if "RANK" not in os.environ or int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return DistInfo(), pick_device(device_name)
    info = DistInfo(int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"]), int(os.environ.get("LOCAL_RANK", 0)))
    device = pick_device(device_name)
    if device.type == "cuda":
        device = torch.device("cuda", info.local_rank)
        torch.cuda.set_device(device)
    dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return info, device


def cosine_lr(step: int, total: int, warmup: int) -> float:
    """Learning-rate factor: linear warm-up over ``warmup`` steps, cosine to 0 at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(total - warmup, 1)
    return 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))


def make_optimizer(model: BevModel, cfg: ExperimentConfig) -> torch.optim.AdamW:
    """AdamW; every parameter of two or more dimensions decays, 1-D ones and scalars do not.

    nanoGPT's rule by dimension: matrices and conv kernels decay, but so do the per-cell bias
    maps (``cell_bias``, ``cartesian_bias``), the level embeddings and the ``(dim, 1, 1)``
    angular mixing weights. Changing the rule would change every trained model and the
    published CPU proof, so the docs say what the code does.
    """
    params = [p for p in model.parameters() if p.requires_grad]
    groups = [{"params": [p for p in params if p.dim() >= 2], "weight_decay": cfg.train.weight_decay},
              {"params": [p for p in params if p.dim() < 2], "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=cfg.train.lr, betas=(0.9, 0.999))


class MetricsLog:
    """Per-epoch rows to ``metrics.csv`` + ``metrics.jsonl`` (+ TensorBoard when installed)."""

    def __init__(self, run: Path) -> None:
        self.csv_path, self.jsonl_path = run / "metrics.csv", run / "metrics.jsonl"
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run / "tensorboard"))
        except ImportError:  # tensorboard is optional
            self.tb = None

    def write(self, row: dict[str, Any]) -> None:
        row = json_safe(row)
        with self.jsonl_path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        new = not self.csv_path.exists()
        with self.csv_path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(row), extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow(row)
        if self.tb is not None:
            for key, value in row.items():
                if isinstance(value, int | float) and key != "epoch":
                    self.tb.add_scalar(key, value, row["epoch"])

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def train(cfg: ExperimentConfig, shards: Path, run: Path, device: str | None = None,
          resume: bool = False, progress: bool = True) -> Path:
    """Train ``cfg`` on ``shards`` into ``run``; returns the path of ``best.pt``."""
    info, dev = setup_distributed(device)
    try:
        return _train(cfg, Path(shards), Path(run), info, dev, resume, progress)
    finally:
        if info.enabled:
            dist.destroy_process_group()


def _prepare_run(run: Path, resume: bool, info: DistInfo) -> None:
    if (run / "last.pt").exists() and not resume:
        raise ConfigError(f"{run} already holds a run (last.pt); pass --resume to continue it, "
                          "or choose another --out")
    if info.is_main:
        run.mkdir(parents=True, exist_ok=True)


def _train(cfg: ExperimentConfig, shards: Path, run: Path, info: DistInfo, dev: torch.device,
           resume: bool, progress: bool) -> Path:
    _prepare_run(run, resume, info)
    torch.manual_seed(cfg.train.seed + info.rank)
    train_set = ShardDataset(shards, cfg.data.train_sessions, cfg.data.image_size, cfg.data.flip_prob)
    val_set = ShardDataset(shards, cfg.data.val_sessions, cfg.data.image_size)
    model = build_model(cfg.model, train_set.grid, train_set.polar, cfg.data.image_size).to(dev)
    if info.is_main:
        (run / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
    if not model.trainable:
        return _fit_prior(model, cfg, train_set, val_set, run, dev, info)
    if getattr(cfg.model.params, "prior_gate", False) and not cfg.train.init_from_prior:
        raise ConfigError("model.aquabev.prior_gate = true needs train.init_from_prior = true: the gate falls "
                          "back to the training prior")
    if cfg.train.init_from_prior and not (resume and (run / "last.pt").exists()):
        model.init_from_prior(torch.from_numpy(prior_counts(train_set).frequency()).to(dev))
    return _optimise(model, cfg, train_set, val_set, run, dev, info, resume, progress)


def prior_counts(dataset: ShardDataset) -> PriorCounts:
    """Per-cell counts over every frame of ``dataset`` (targets only, no images)."""
    shape = dataset.grid.shape
    occ, obs, vis_occ, vis = (np.zeros(shape, np.int64) for _ in range(4))
    for block in dataset.iter_targets():
        occupied = block.grid == OCCUPIED
        occ += occupied.sum(0)
        obs += block.observed.sum(0)
        vis_occ += (occupied & block.visible).sum(0)
        vis += block.visible.sum(0)
    return PriorCounts(occ, obs, vis_occ, vis)


def _fit_prior(model: PriorModel, cfg: ExperimentConfig, train_set: ShardDataset, val_set: ShardDataset,
               run: Path, dev: torch.device, info: DistInfo) -> Path:
    model.fit(prior_counts(train_set), cfg.model.params.threshold, cfg.model.params.fit_threshold)
    best = run / "best.pt"
    if info.is_main:
        val = _validate(model, cfg, val_set, dev)
        log.info("prior: threshold %.3f, val Visible IoU %.4f", float(model.threshold), val[SELECTION_METRIC])
        row = {"epoch": 0, "step": 0, **{f"val_{k}": v for k, v in val.items()}}
        MetricsLog(run).write(row)
        for name in ("best.pt", "last.pt"):
            save_checkpoint(run / name, model, cfg, epoch=0, step=0, val_metrics=json_safe(val))
    return best


def _validate(model: BevModel, cfg: ExperimentConfig, val_set: ShardDataset, dev: torch.device) -> dict[str, float]:
    indices = strided_subset(len(val_set), cfg.train.val_max_frames)
    return evaluate_model(model, val_set, indices, cfg.train.eval_batch_size, dev,
                          cfg.data.num_workers, cfg.train.amp).summary


def _score(metrics: dict[str, float]) -> float:
    value = metrics.get(SELECTION_METRIC, math.nan)
    return -math.inf if value is None or math.isnan(value) else float(value)


def _optimise(model: BevModel, cfg: ExperimentConfig, train_set: ShardDataset, val_set: ShardDataset,
              run: Path, dev: torch.device, info: DistInfo, resume: bool, progress: bool) -> Path:
    tc = cfg.train
    sampler = BlockShuffleSampler(train_set.offsets, tc.batch_size, cfg.data.block_size, tc.seed,
                                  info.rank, info.world_size, tc.max_steps_per_epoch)
    if len(sampler) == 0:
        raise ConfigError(f"train.batch_size {tc.batch_size} exceeds the {len(train_set)} training frames "
                          f"per rank of sessions {cfg.data.train_sessions}")
    loader = DataLoader(train_set, batch_sampler=sampler, num_workers=cfg.data.num_workers,
                        pin_memory=dev.type == "cuda", persistent_workers=cfg.data.num_workers > 0)
    optimizer = make_optimizer(model, cfg)
    total = tc.epochs * len(sampler)
    warmup = int(tc.warmup_fraction * total)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: cosine_lr(s, total, warmup))
    state = _resume_state(run / "last.pt", model, optimizer, scheduler, dev) if resume else {}
    start_epoch, step, best_score = state.get("epoch", 0), state.get("step", 0), state.get("best_score", -math.inf)
    net = DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None) \
        if info.enabled else model
    mix_rng = np.random.default_rng((tc.seed, info.rank, start_epoch))
    photo_rng = torch.Generator().manual_seed(tc.seed * 1_000_003 + info.rank * 1009 + start_epoch)
    metrics_log = MetricsLog(run) if info.is_main else None
    for epoch in range(start_epoch, tc.epochs):
        sampler.set_epoch(epoch)
        t0 = time.perf_counter()
        net.train()
        sums: dict[str, float] = {}
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{tc.epochs}", disable=not (progress and info.is_main),
                   leave=False, dynamic_ncols=True)
        for raw in bar:
            batch = _augment(to_train_batch(raw, dev), cfg, mix_rng, photo_rng, model.uses_geometry)
            parts = _train_step(net, model, batch, optimizer, scheduler, cfg)
            step += 1
            for key, value in parts.items():
                sums[key] = sums.get(key, 0.0) + value
            bar.set_postfix(loss=f"{parts['loss']:.4f}", lr=f"{scheduler.get_last_lr()[0]:.2e}")
        seconds = time.perf_counter() - t0
        if info.is_main:
            row = {"epoch": epoch + 1, "step": step, "lr": scheduler.get_last_lr()[0],
                   **{f"train_{k}": v / len(sampler) for k, v in sums.items()}, "train_seconds": seconds,
                   "train_samples_per_s": len(sampler) * tc.batch_size * info.world_size / seconds}
            best_score = _end_of_epoch(model, cfg, val_set, run, dev, row, best_score, metrics_log,
                                       optimizer=optimizer.state_dict(), scheduler=scheduler.state_dict())
        if info.enabled:
            dist.barrier()  # the other ranks wait for rank 0's validation and checkpoint
    if metrics_log is not None:
        metrics_log.close()
    if info.is_main and tc.selection != "best":
        apply_selection(run, tc.selection, tc.selection_window)
    return run / "best.pt"


def smoothed_scores(scores: list[float], window: int) -> list[float]:
    """Mean of ``scores`` over a window of ``window`` epochs centred on each (truncated at the
    ends, NaN-free scores only)."""
    half = window // 2
    out = []
    for k in range(len(scores)):
        part = [v for v in scores[max(0, k - half):k + half + 1] if not math.isnan(v)]
        out.append(sum(part) / len(part) if part else -math.inf)
    return out


def select_epoch(scores: list[float], rule: str = "best", window: int = 3) -> int:
    """The 1-based epoch that ``rule`` picks from the validation ``scores`` of epochs 1..N:
    "best" the highest score (the earliest of ties, as the training loop keeps the first),
    "smoothed" the highest ``smoothed_scores`` (ties: the later epoch, whose own score is used
    to break them first)."""
    if not scores:
        raise ValueError("no epochs to select from")
    clean = [-math.inf if v is None or math.isnan(v) else float(v) for v in scores]
    if rule == "best":
        return max(range(len(clean)), key=lambda k: (clean[k], -k)) + 1
    if rule == "smoothed":
        smooth = smoothed_scores([math.nan if v == -math.inf else v for v in clean], window)
        return max(range(len(clean)), key=lambda k: (smooth[k], clean[k], k)) + 1
    raise ConfigError(f"train.selection: unknown rule {rule!r}")


def epoch_checkpoint(run: Path, epoch: int) -> Path:
    return run / "epochs" / f"epoch_{epoch:03d}.pt"


def metrics_by_epoch(run: Path) -> dict[int, dict[str, Any]]:
    """``RUN/metrics.jsonl`` by epoch (empty where there is none); a resumed run may repeat an
    epoch: the last row wins."""
    log_path = run / "metrics.jsonl"
    if not log_path.exists():
        return {}
    rows = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]
    return {int(r["epoch"]): r for r in rows}


def apply_selection(run: Path, rule: str, window: int) -> int:
    """Make ``best.pt`` the epoch ``rule`` picks from ``metrics.jsonl`` (the per-epoch
    checkpoints must exist); writes ``selection.json``; returns the epoch."""
    by_epoch = metrics_by_epoch(run)
    epochs = sorted(by_epoch)
    scores = [_score({SELECTION_METRIC: by_epoch[e].get(f"val_{SELECTION_METRIC}")}) for e in epochs]
    chosen = epochs[select_epoch(scores, rule, window) - 1]
    with atomic_output(run / "best.pt") as tmp:
        shutil.copyfile(epoch_checkpoint(run, chosen), tmp)
    write_text_atomic(run / "selection.json", json.dumps(
        {"rule": rule, "window": window, "epoch": chosen, "scores": scores,
         "smoothed": smoothed_scores(scores, window) if rule == "smoothed" else None}, indent=2) + "\n")
    log.info("selection %s (window %d): epoch %d", rule, window, chosen)
    return chosen


def _augment(batch: TrainBatch, cfg: ExperimentConfig, rng: np.random.Generator,
             photo_rng: torch.Generator, equal_geometry: bool = False) -> TrainBatch:
    """Batch-level augmentation: murkier water (``water``, ``aquabev.water``), random water
    (``photometric``), then MixUp with probability
    ``mixup_prob`` (one Beta(alpha, alpha) weight, a random partner; with ``equal_geometry``,
    for projection-based models, a partner of the same camera geometry)."""
    if cfg.data.water > 0:
        batch = dataclasses.replace(batch, images=water_augment(batch.images, batch.geometry, cfg.data.water,
                                                                photo_rng))
    if cfg.data.photometric > 0:
        batch = dataclasses.replace(batch, images=photometric_jitter(batch.images, cfg.data.photometric, photo_rng))
    if cfg.data.mixup_prob <= 0 or rng.random() >= cfg.data.mixup_prob:
        return batch
    lam = float(rng.beta(cfg.data.mixup_alpha, cfg.data.mixup_alpha))
    if equal_geometry:
        return mixup(batch, lam, geometry_partners(batch.geometry, rng))
    partner = torch.from_numpy(rng.permutation(len(batch.images))).to(batch.images.device)
    return mixup(batch, lam, partner)


def _train_step(net: torch.nn.Module, model: BevModel, batch: TrainBatch, optimizer: torch.optim.Optimizer,
                scheduler: torch.optim.lr_scheduler.LRScheduler, cfg: ExperimentConfig) -> dict[str, float]:
    """Forward (autocast on CUDA), loss, backward, clip, step; the loss parts as floats."""
    with autocast_for(batch.images.device, cfg.train.amp):
        output = net(batch.images, batch.geometry)
    parts = model.loss(output, batch.target, batch.weight)
    optimizer.zero_grad(set_to_none=True)
    parts["loss"].backward()
    if cfg.train.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
    optimizer.step()
    scheduler.step()
    return {key: float(value.detach()) for key, value in parts.items()}


def _end_of_epoch(model: BevModel, cfg: ExperimentConfig, val_set: ShardDataset, run: Path, dev: torch.device,
                  row: dict[str, Any], best_score: float, metrics_log: MetricsLog, **resume_state: Any) -> float:
    """Validate, log, write ``last.pt`` and (if Visible IoU improved) ``best.pt``; new best score."""
    val = _validate(model, cfg, val_set, dev)
    score = _score(val)
    improved = score > best_score or not (run / "best.pt").exists()
    best_score = max(best_score, score)
    metrics_log.write({**row, **{f"val_{k}": v for k, v in val.items()}, "best": improved})
    log.info("epoch %d: loss %.4f, val Visible IoU %.4f%s", row["epoch"], row.get("train_loss", math.nan),
             val[SELECTION_METRIC], " (best)" if improved else "")
    extra = {"epoch": row["epoch"], "step": row["step"], "val_metrics": json_safe(val)}
    if improved:
        save_checkpoint(run / "best.pt", model, cfg, **extra)
    if cfg.train.save_every_epoch or cfg.train.selection != "best":
        epoch_checkpoint(run, row["epoch"]).parent.mkdir(exist_ok=True)
        save_checkpoint(epoch_checkpoint(run, row["epoch"]), model, cfg, **extra)
    save_checkpoint(run / "last.pt", model, cfg, **extra, best_score=best_score, **resume_state)
    return best_score


def _resume_state(path: Path, model: BevModel, optimizer: torch.optim.Optimizer,
                  scheduler: torch.optim.lr_scheduler.LRScheduler, dev: torch.device) -> dict[str, Any]:
    """Load ``last.pt`` into model, optimizer and scheduler; {} when there is none."""
    if not path.exists():
        return {}
    payload = read_checkpoint(path, dev)
    model.load_state_dict(payload["model"])
    optimizer.load_state_dict(payload["optimizer"])
    scheduler.load_state_dict(payload["scheduler"])
    log.info("resumed %s at epoch %d", path, payload["epoch"])
    return {"epoch": payload["epoch"], "step": payload["step"], "best_score": payload["best_score"]}
