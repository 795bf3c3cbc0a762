"""Train and evaluate a list of variants x seeds under one protocol; tabulate mean ± std.

Layout under ``out``::

    <entry>/seed_<s>/run/       the training run (best.pt, last.pt, metrics.csv, ...)
    <entry>/seed_<s>/eval/      ``aquabev eval --shuffle-images`` output on the test sessions
    results.json                every entry x seed: test metrics, validation Visible / Observed
                                IoU, logit spread, the image-shuffle test, params
    table.md, table.tex         one row per entry, mean and sample std over seeds; table.md
                                adds the checks (validation, logit spread, shuffle drop) per
                                entry and per seed

Entries are configs (Table 2: the ablation variants), or, with ``encoders``, one config with
its encoder replaced (Table 3: the encoder study, with parameter counts and validation IoU),
or ``table1_entries`` (Table 1: the prior, the seven transferred baselines and AquaBEV, each
with its own seeds: 0 for the transferred methods, 0-2 for AquaBEV, as the paper does; written
to ``table1.md`` / ``table1.tex`` with Representation, Geometry, the metrics, parameters and
inference ms per frame; table1.md adds the same checks). Finished pieces are reused per entry
and seed, so an interrupted benchmark continues where it stopped.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from .checkpoint import load_model
from .config import load_config
from .data import ShardDataset, batch_geometry
from .evaluate import EvalReport, evaluate, json_safe, pick_device
from .model.pretrained import published_params_m
from .model.registry import VARIANTS
from .tables import (
    CHECK_COLUMNS,
    ENCODER_COLUMNS,
    METRIC_COLUMNS,
    SEED_COLUMNS,
    TABLE1_COLUMNS,
    results_table,
)
from .train import train

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BenchEntry:
    name: str  # directory name under out
    label: str  # table row label
    config: str  # bundled config name or TOML path
    overrides: tuple[str, ...] = ()
    seeds: tuple[int, ...] | None = None  # this entry's own seeds (Table 1); None: the benchmark's
    representation: str = ""  # Table 1's descriptive columns
    geometry: str = ""


# Table 1: (entry, paper config, tiny config, representation, geometry, seeds), in the paper's order.
TABLE1 = (
    ("prior", "prior", "prior", "Per-cell frequency", "None (no image)", (0,)),
    ("surroundocc", "surroundocc", "tiny_surroundocc", "Dense voxel", "Projection based", (0,)),
    ("bevformer", "bevformer", "tiny_bevformer", "BEV queries", "Projection based", (0,)),
    ("voxformer", "voxformer", "tiny_voxformer", "Sparse voxel", "Projection based", (0,)),
    ("monoscene", "monoscene", "tiny_monoscene", "Dense voxel", "Projection based", (0,)),
    ("tpvformer", "tpvformer", "tiny_tpvformer", "Tri perspective", "Projection based", (0,)),
    ("occformer", "occformer", "tiny_occformer", "Dual path voxel", "Projection based", (0,)),
    ("gaussianformer", "gaussianformer", "tiny_gaussianformer", "Sparse Gaussian", "Calibration free", (0,)),
    ("aquabev", "paper", "tiny_pretrained", "Polar latent field", "Calibration free", (0, 1, 2)),
)
SCALES = ("paper", "tiny")


def table1_entries(scale: str = "paper", overrides: Sequence[str] = (), seeds: Sequence[int] | None = None
                   ) -> list[BenchEntry]:
    """The nine rows of Table 1 at ``scale`` ("paper" or "tiny": the CPU configs, one
    protocol for every row); ``seeds`` replaces every row's own seeds when given."""
    if scale not in SCALES:
        raise ValueError(f"scale {scale!r}, expected one of {SCALES}")
    entries = []
    for name, paper, tiny, representation, geometry, own_seeds in TABLE1:
        config = paper if scale == "paper" else tiny
        variant = load_config(config, list(overrides)).model.variant
        entries.append(BenchEntry(name, VARIANTS[variant].label, config, tuple(overrides),
                                  tuple(seeds) if seeds else own_seeds, representation, geometry))
    return entries


def config_entries(configs: Sequence[str], overrides: Sequence[str] = ()) -> list[BenchEntry]:
    """One entry per config, labelled with its variant's table label, and with the config's
    name beside it where two entries share a variant (``tiny`` and ``tiny_pretrained``)."""
    labels = [VARIANTS[load_config(name, list(overrides)).model.variant].label for name in configs]
    return [BenchEntry(Path(name).stem, label if labels.count(label) == 1 else f"{label} ({Path(name).stem})",
                       name, tuple(overrides)) for name, label in zip(configs, labels, strict=True)]


def encoder_entries(config: str, encoders: Sequence[str], overrides: Sequence[str] = ()) -> list[BenchEntry]:
    """One entry per encoder of the encoder study, on top of ``config``. ``ENCODER@WEIGHTS``
    also sets ``model.pretrained`` (``tf_efficientnet_lite0@package:efficientnet_lite0``)."""
    entries = []
    for spec in encoders:
        enc, _, weights = spec.partition("@")
        extra = (f'model.encoder="{enc}"', *((f'model.pretrained="{weights}"',) if weights else ()))
        name = f"{Path(config).stem}-{enc}" + (f"-{weights.replace(':', '_')}" if weights else "")
        entries.append(BenchEntry(name, f"{enc} ({weights})" if weights else enc, config, (*overrides, *extra)))
    return entries


def run_entry(entry: BenchEntry, seed: int, shards: Path, out: Path, device: str | None,
              sessions: Sequence[int] | None, progress: bool) -> dict[str, Any]:
    """Train (or resume) and evaluate one entry at one seed; returns its result record."""
    where = out / entry.name / f"seed_{seed}"
    metrics_path = where / "eval" / "metrics.json"
    cfg = load_config(entry.config, [*entry.overrides, f"train.seed={seed}"])
    if not metrics_path.exists() or EvalReport.from_dict(json.loads(metrics_path.read_text())).shuffle is None:
        best = train(cfg, shards, where / "run", device=device, resume=True, progress=progress)
        evaluate(best, shards, sessions, where / "eval", device=device, num_workers=cfg.data.num_workers,
                 shuffle_images=True)
    report = EvalReport.from_dict(json.loads(metrics_path.read_text()))
    model, cfg, payload = load_model(where / "run" / "best.pt")
    val = payload.get("val_metrics") or {}
    timing_path = where / "eval" / "inference.json"
    if not timing_path.exists():
        ms = inference_ms_per_frame(model, ShardDataset(shards, sessions or cfg.data.test_sessions,
                                                        cfg.data.image_size), device)
        timing_path.write_text(json.dumps({"inference_ms": ms, "device": str(pick_device(device))}) + "\n")
    return {"entry": entry.name, "label": entry.label, "seed": seed, **report.metrics,
            **{f"shuffle_{k}": v for k, v in (report.shuffle or {}).items()},
            **{f"val_{k}": val.get(k) for k in ("visible_iou", "observed_iou", "logit_spread")},
            "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
            "backbone_params_m": None if cfg.model.variant == "prior" else published_params_m(cfg.model.timm_name),
            "inference_ms": json.loads(timing_path.read_text())["inference_ms"]}


def inference_ms_per_frame(model, dataset: ShardDataset, device: str | None, frames: int = 8) -> float:
    """Median wall ms of one forward pass at batch 1 over ``frames`` test frames (after one
    warm-up), in eval mode without gradients, on ``device``; loading is not timed."""
    dev = pick_device(device)
    model = model.to(dev).eval()
    times = []
    with torch.inference_mode():
        for k, index in enumerate([0, *range(min(frames, len(dataset)))]):
            batch = torch.utils.data.default_collate([dataset[index]])
            images, geometry = batch["image"].to(dev).float(), batch_geometry(batch, dev)
            if dev.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            model(images, geometry)
            if dev.type == "cuda":
                torch.cuda.synchronize()
            if k:  # the first pass is the warm-up
                times.append(1e3 * (time.perf_counter() - t0))
    return float(sorted(times)[len(times) // 2])


def benchmark(shards: Path, entries: Sequence[BenchEntry], seeds: Sequence[int], out: Path,
              device: str | None = None, sessions: Sequence[int] | None = None,
              table: str = "metrics", progress: bool = True) -> Path:
    """Run every entry x seed, write ``results.json`` and the table; returns ``table.md``."""
    out.mkdir(parents=True, exist_ok=True)
    records = []
    for entry in entries:
        for seed in entry.seeds or seeds:
            log.info("benchmark: %s seed %d", entry.name, seed)
            records.append(run_entry(entry, seed, shards, out, device, sessions, progress))
            (out / "results.json").write_text(json.dumps(json_safe(records), indent=2) + "\n")
    rows = [(entry.label, _by_metric([r for r in records if r["entry"] == entry.name])) for entry in entries]
    where = f"Test sessions {list(sessions) if sessions else 'of the config'}"
    if table == "table1":
        texts = [(e.representation, e.geometry) for e in entries]
        seed_note = "; ".join(f"{e.label}: {list(e.seeds or seeds)}" for e in entries if len(e.seeds or seeds) > 1)
        caption = (f"{where}; seeds 0 unless noted ({seed_note}: mean ± sample std); inference ms per frame at "
                   f"batch 1 on {pick_device(device).type}")
        markdown, latex = results_table(rows, TABLE1_COLUMNS, caption, texts=texts,
                                        text_titles=("Representation", "Geometry"))
        # The checks say what the table cannot: the validation scores the selection saw, and
        # whether a row reads the image at all (the shuffle drop).
        markdown += "\n" + _checks_tables(entries, records, rows, caption)
        (out / "table1.md").write_text(markdown)
        (out / "table1.tex").write_text(latex)
        return out / "table1.md"
    columns = ENCODER_COLUMNS if table == "encoders" else METRIC_COLUMNS
    caption = f"{where}; mean ± sample std over seeds {list(seeds)}"
    markdown, latex = results_table(rows, columns, caption)
    if table != "encoders":
        markdown += "\n" + _checks_tables(entries, records, rows, caption)
    (out / "table.md").write_text(markdown)
    (out / "table.tex").write_text(latex)
    return out / "table.md"


def _checks_tables(entries: Sequence[BenchEntry], records: Sequence[dict[str, Any]],
                   rows: Sequence[tuple[str, dict[str, list[float]]]], caption: str) -> str:
    """Markdown: validation scores, logit spread and the image-shuffle drop per entry (mean ±
    std), then every entry x seed on its own row."""
    checks, _ = results_table(rows, CHECK_COLUMNS, caption)
    per_seed = [(f"{entry.label}, seed {r['seed']}", _by_metric([r]))
                for entry in entries for r in records if r["entry"] == entry.name]
    seeds, _ = results_table(per_seed, SEED_COLUMNS, "per seed", bold=False)
    return (f"Validation (the checkpoint's {VAL_NOTE}), logit spread and the image-shuffle test "
            f"(test sessions, every frame given an image of another scene):\n\n{checks}\nPer seed:\n\n{seeds}")


VAL_NOTE = "validation metrics, on train.val_max_frames frames of the validation sessions"


def _by_metric(records: Sequence[dict[str, Any]]) -> dict[str, list[float]]:
    keys = {k for r in records for k, v in r.items() if isinstance(v, int | float) and k != "seed"}
    return {k: [float("nan") if r.get(k) is None else float(r[k]) for r in records] for k in keys}
