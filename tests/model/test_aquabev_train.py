"""Training end to end on synthetic shards: overfitting a few frames, the CLI (train, resume,
eval, predict, prior) and the files each command promises."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from aquabev.cli import main
from aquabev.config import ModelConfig
from aquabev.data import ShardDataset, to_train_batch
from aquabev.evaluate import evaluate_model
from aquabev.hparams import AquaBEVParams
from aquabev.model.registry import build_model

TINY = ["--set", 'model.encoder="resnet10t"', "--set", "model.embed_dim=16", "--set", "model.num_heads=2",
        "--set", "model.num_cross_layers=1", "--set", "model.aquabev.num_azimuth=24", "--set", "model.aquabev.num_range=24",
        "--set", "data.image_height=32", "--set", "data.image_width=48", "--set", "data.num_workers=0",
        "--set", "train.batch_size=4", "--set", "train.eval_batch_size=8", "--set", "data.train_sessions=[2, 3]",
        "--no-progress"]


@pytest.mark.slow
def test_overfitting_two_frames_reaches_near_perfect_observed_iou(shard_root: Path) -> None:
    """Visible IoU also scores the never-supervised unknown cells, so it is not the target here."""
    torch.manual_seed(0)
    ds = ShardDataset(shard_root, [2], (48, 80))
    cfg = ModelConfig(encoder="resnet10t", embed_dim=32, num_heads=2, num_cross_layers=1,
                      params=AquaBEVParams(num_azimuth=48, num_range=48), feature_levels=(-1,))
    model = build_model(cfg, ds.grid, ds.polar, (48, 80))
    batch = to_train_batch(torch.utils.data.default_collate(ds.__getitems__([0, 1])), torch.device("cpu"))
    optimizer = torch.optim.AdamW(model.parameters(), lr=5e-3)
    model.train()
    for _ in range(60):
        loss = model.loss(model(batch.images), batch.target, batch.weight)["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    summary = evaluate_model(model, ds, [0, 1], batch_size=2).summary
    assert summary["observed_iou"] > 0.95, summary


@pytest.mark.slow
def test_cli_train_resume_eval_predict(shard_root: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    main(["train", "--shards", str(shard_root), "--config", "tiny", "--out", str(run),
          "--set", "train.epochs=1", *TINY])
    assert {"best.pt", "last.pt", "metrics.csv", "metrics.jsonl", "config.json"} <= {p.name for p in run.iterdir()}
    with pytest.raises(SystemExit) as exit_info:  # an existing run is not overwritten
        main(["train", "--shards", str(shard_root), "--config", "tiny", "--out", str(run), *TINY])
    assert exit_info.value.code == 2
    main(["train", "--shards", str(shard_root), "--config", "tiny", "--out", str(run), "--resume",
          "--set", "train.epochs=2", *TINY])
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2] and "val_visible_iou" in rows[0]

    out = tmp_path / "eval"
    main(["eval", "--checkpoint", str(run / "best.pt"), "--shards", str(shard_root), "--session", "4",
          "--out", str(out), "--workers", "0", "--figure-frames", "2"])
    report = json.loads((out / "metrics.json").read_text())
    for key in ("visible_iou", "observed_iou", "near_iou", "mid_iou", "far_iou", "range_macro", "bf1", "chamfer_m"):
        assert key in report["metrics"]
    assert report["sessions"] == [4] and report["metrics"]["frames"] == 10
    frames = pq.read_table(out / "frames.parquet")
    assert frames.num_rows == 10 and {"scene", "frame", "stamp_ns", "visible_iou", "bf1"} <= set(frames.column_names)
    assert "| AquaBEV |" in (out / "table.md").read_text() and r"\toprule" in (out / "table.tex").read_text()
    assert cv2.imread(str(out / "qualitative.png")) is not None

    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), np.full((60, 90, 3), 128, np.uint8))
    main(["predict", "--checkpoint", str(run / "best.pt"), "--out", str(tmp_path / "pred"), str(image)])
    npz = np.load(tmp_path / "pred" / "frame_bev.npz")
    assert npz["probability"].shape == (100, 150) and npz["occupied"].dtype == bool
    assert not npz["probability"][~npz["valid"]].any()
    assert cv2.imread(str(tmp_path / "pred" / "frame_bev.png")).shape[:2] == (100, 150)


def test_cli_prior_is_evaluated_like_a_model(shard_root: Path, tmp_path: Path) -> None:
    run = tmp_path / "prior"
    # The synthetic obstacles are occupied in fewer than half of the frames that observe them,
    # so the 0.5 threshold would predict nothing: use the fitted threshold here.
    main(["train", "--shards", str(shard_root), "--config", "prior", "--out", str(run), *TINY,
          "--set", "model.prior.fit_threshold=true"])
    main(["eval", "--checkpoint", str(run / "best.pt"), "--shards", str(shard_root), "--out",
          str(tmp_path / "eval"), "--workers", "0", "--figure-frames", "1"])
    report = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert report["variant"] == "prior" and report["sessions"] == [4]
    assert report["metrics"]["visible_iou"] > 0  # the synthetic obstacles overlap near the axis


def test_cli_help_and_bad_values(capsys: pytest.CaptureFixture[str]) -> None:
    for command in ([], ["train"], ["eval"], ["predict"], ["benchmark"]):
        main([*command, "--help"])
        assert "Usage: aquabev" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--shards", "x"])  # --out missing
    assert exit_info.value.code == 2
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--shards", "x", "--out", "y", "--config", "no_such_config"])
    assert exit_info.value.code == 2 and "unknown config" in capsys.readouterr().err


@pytest.mark.slow
def test_benchmark_tabulates_mean_and_sample_std_over_seeds(shard_root: Path, tmp_path: Path) -> None:
    from aquabev.benchmark import benchmark, config_entries

    overrides = [o for o in TINY[1::2] if "=" in o] + ["train.epochs=1", "train.max_steps_per_epoch=2"]
    entries = config_entries(["prior", "tiny"], overrides)
    table = benchmark(shard_root, entries, [0, 1], tmp_path / "bench", device="cpu", progress=False)
    records = json.loads((tmp_path / "bench" / "results.json").read_text())
    assert [(r["entry"], r["seed"]) for r in records] == [("prior", 0), ("prior", 1), ("tiny", 0), ("tiny", 1)]
    text = table.read_text()
    assert "| AquaBEV |" in text and "| Prior (per-cell frequency) |" in text
    # The prior ignores the seed: its spread is exactly zero; the trained model's is not.
    prior_row = next(line for line in text.splitlines() if line.startswith("| Prior"))
    assert "± 0.0" in prior_row
    # The checks: validation, logit spread and the image-shuffle drop, per entry and per seed.
    assert "Shuffle drop Vis." in text and "| AquaBEV, seed 1 |" in text and "| Prior (per-cell frequency), seed 0 |" in text
    for r in records:
        assert {"val_visible_iou", "val_observed_iou", "logit_spread", "shuffle_visible_iou_drop",
                "shuffle_observed_iou_drop"} <= set(r)
    assert records[0]["shuffle_visible_iou_drop"] == 0 and records[0]["backbone_params_m"] is None
    assert round(records[2]["backbone_params_m"], 1) == 5.4  # resnet10t with its classifier
    first = (tmp_path / "bench" / "tiny" / "seed_0" / "eval" / "metrics.json").stat().st_mtime
    benchmark(shard_root, entries[1:], [0], tmp_path / "bench", device="cpu", progress=False)
    assert (tmp_path / "bench" / "tiny" / "seed_0" / "eval" / "metrics.json").stat().st_mtime == first  # reused


def test_encoder_study_entries_override_only_the_encoder() -> None:
    from aquabev.benchmark import encoder_entries
    from aquabev.config import load_config

    entries = encoder_entries("paper", ["resnet50", "dinov2_small"])
    assert [e.name for e in entries] == ["paper-resnet50", "paper-dinov2_small"]
    cfg = load_config(entries[1].config, list(entries[1].overrides))
    assert cfg.model.encoder == "dinov2_small" and cfg.model.timm_name == "vit_small_patch14_dinov2"
    assert cfg.model.embed_dim == load_config("paper").model.embed_dim
    weighted = encoder_entries("tiny", ["tf_efficientnet_lite0@package:efficientnet_lite0"])[0]
    assert weighted.name == "tiny-tf_efficientnet_lite0-package_efficientnet_lite0"
    cfg = load_config(weighted.config, list(weighted.overrides))
    assert cfg.model.encoder == "tf_efficientnet_lite0" and cfg.model.pretrained == "package:efficientnet_lite0"
