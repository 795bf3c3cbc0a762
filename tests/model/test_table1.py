"""``aquabev benchmark --table 1``: the nine rows train and evaluate (2 steps each on the
synthetic shards), per-entry seeds, table1.md / table1.tex with the paper's columns, resume."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from aquabev.benchmark import table1_entries
from aquabev.cli import main

SMALL = ["train.epochs=1", "train.max_steps_per_epoch=2", 'model.encoder="resnet10t"', 'model.pretrained="none"',
         "model.embed_dim=16", "model.num_heads=2", "model.num_cross_layers=1", "data.image_height=32", "data.image_width=48",
         "data.num_workers=0", "train.batch_size=4", "train.eval_batch_size=8", "data.train_sessions=[2, 3]",
         "train.val_max_frames=4"]


def test_table1_rows_use_the_paper_seeds_and_one_protocol_per_scale() -> None:
    entries = table1_entries("tiny")
    assert [e.name for e in entries] == ["prior", "surroundocc", "bevformer", "voxformer", "monoscene",
                                         "tpvformer", "occformer", "gaussianformer", "aquabev"]
    assert {e.seeds for e in entries[:-1]} == {(0,)} and entries[-1].seeds == (0, 1, 2)
    assert [e.config for e in table1_entries("paper")][1:] == [
        "surroundocc", "bevformer", "voxformer", "monoscene", "tpvformer", "occformer", "gaussianformer", "paper"]
    from aquabev.config import load_config

    tiny = load_config("tiny_pretrained")  # the tiny AquaBEV row: its encoder is the pretrained one
    assert entries[-1].config == "tiny_pretrained"
    for e in entries[1:]:  # the tiny protocol: encoder, input, normalisation, optimiser, steps, bias init
        cfg = load_config(e.config)
        protocol = [(c.model.encoder, c.model.pretrained, c.model.input_norm, c.model.embed_dim, c.data.image_size,
                     c.train, c.data.photometric) for c in (cfg, tiny)]
        assert protocol[0] == protocol[1], e.config


@pytest.mark.slow
def test_benchmark_table1_trains_every_row_and_writes_the_table(shard_root: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "table1"
    args = ["benchmark", "--shards", str(shard_root), "--table", "1", "--scale", "tiny", "--out", str(out),
            "--device", "cpu", "--no-progress", *[a for o in SMALL for a in ("--set", o)]]
    main(args)
    records = json.loads((out / "results.json").read_text())
    assert [(r["entry"], r["seed"]) for r in records][-3:] == [("aquabev", 0), ("aquabev", 1), ("aquabev", 2)]
    assert len(records) == 11
    assert all(r["inference_ms"] > 0 and r["params_m"] >= 0 for r in records)
    text = (out / "table1.md").read_text()
    header = text.splitlines()[0]
    for column in ("Representation", "Geometry", "Visible", "Observed", "Near", "Mid", "Far", "R Macro",
                   "bF1@2", "Chamfer", "Params (M)", "ms/frame"):
        assert column in header
    assert "| GaussianFormer† | Sparse Gaussian | Calibration free |" in text
    assert "| BEVFormer | BEV queries | Projection based |" in text
    assert "Shuffle drop Vis." in text and "| AquaBEV, seed 2 |" in text  # the checks tables beside it
    assert r"GaussianFormer$^{\dagger}$" in (out / "table1.tex").read_text()
    first = (out / "voxformer" / "seed_0" / "eval" / "metrics.json").stat().st_mtime
    main(args)  # resumes: every entry and seed is reused
    assert (out / "voxformer" / "seed_0" / "eval" / "metrics.json").stat().st_mtime == first


def test_benchmark_rows_of_one_variant_are_told_apart_by_their_config() -> None:
    from aquabev.benchmark import config_entries

    labels = [e.label for e in config_entries(["tiny_pretrained", "tiny", "prior"])]
    assert labels == ["AquaBEV (tiny_pretrained)", "AquaBEV (tiny)", "Prior (per-cell frequency)"]
    assert [e.label for e in config_entries(["tiny", "prior"])] == ["AquaBEV", "Prior (per-cell frequency)"]
