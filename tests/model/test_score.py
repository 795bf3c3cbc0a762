"""The predictions format and the scorer: eval equals predict then score, encodings keep the
decisions, mismatched predictions are refused in one line, the docs' numpy-only writer scores."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

from aquabev.cli import main
from aquabev.predictions_format import ENCODINGS, THRESHOLD, decisions, encode
from aquabev.score import score
from uscenes_tools.errors import FormatError

DOCS = Path(__file__).resolve().parents[2] / "docs" / "predictions_format.md"
SMALL = ['model.encoder="resnet10t"', "model.embed_dim=16", "model.num_heads=2", "model.num_cross_layers=1",
         "model.aquabev.num_azimuth=24", "model.aquabev.num_range=24", "data.image_height=32", "data.image_width=48",
         "train.eval_batch_size=4"]


@pytest.fixture(scope="module")
def checkpoint(shard_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small AquaBEV network at random init (its output depends on the image), its output bias
    set from a random frequency map in [0.2, 0.8] so that it predicts occupied and free cells
    alike."""
    import torch

    from aquabev.checkpoint import save_checkpoint
    from aquabev.config import load_config
    from aquabev.data import ShardDataset
    from aquabev.model.registry import build_model

    torch.manual_seed(0)
    cfg = load_config("tiny", SMALL)
    shards = ShardDataset(shard_root, [4], cfg.data.image_size)
    model = build_model(cfg.model, shards.grid, shards.polar, cfg.data.image_size)
    frequency = torch.from_numpy(np.random.default_rng(0).uniform(0.2, 0.8, shards.grid.shape)).float()
    model.init_from_prior(frequency)
    path = tmp_path_factory.mktemp("score") / "mixed.pt"
    save_checkpoint(path, model, cfg, epoch=0)
    return path


@pytest.fixture(scope="module")
def evaluated(checkpoint: Path, shard_root: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("eval")
    main(["eval", "--checkpoint", str(checkpoint), "--shards", str(shard_root), "--session", "4",
          "--out", str(out), "--workers", "0", "--figure-frames", "0"])
    return json.loads((out / "metrics.json").read_text())["metrics"]


def _predict(checkpoint: Path, shard_root: Path, out: Path, encoding: str) -> Path:
    main(["predict", "--checkpoint", str(checkpoint), "--shards", str(shard_root), "--session", "4",
          "--out", str(out), "--encoding", encoding, "--workers", "0", "--no-progress"])
    return out


def test_eval_equals_predict_then_score_bit_for_bit(checkpoint, shard_root, evaluated, tmp_path) -> None:
    preds = _predict(checkpoint, shard_root, tmp_path / "preds.zarr", "float32")
    main(["score", "--predictions", str(preds), "--shards", str(shard_root), "--session", "4",
          "--out", str(tmp_path / "score")])
    scored = json.loads((tmp_path / "score" / "metrics.json").read_text())
    assert scored["metrics"] == evaluated
    assert scored["metrics"]["logit_spread"] > 0  # the model's output varies with the image
    assert scored["producer"]["variant"] == "aquabev" and not (tmp_path / "preds.zarr.tmp").exists()


def test_quantised_predictions_keep_every_decision(checkpoint, shard_root, evaluated, tmp_path) -> None:
    preds = _predict(checkpoint, shard_root, tmp_path / "preds.zarr", "uint8")
    metrics = score(preds, shard_root / "session_04").to_dict()["metrics"]  # NaN -> null, as in the file
    assert {k: v for k, v in metrics.items() if k != "logit_spread"} == \
        {k: v for k, v in evaluated.items() if k != "logit_spread"}
    assert 0 < metrics["visible_iou"] < 1  # both kinds of decision are made
    assert metrics["logit_spread"] == pytest.approx(evaluated["logit_spread"], abs=0.02)


@pytest.mark.parametrize("encoding", sorted(ENCODINGS))
def test_every_encoding_keeps_the_decision_at_the_threshold(encoding: str) -> None:
    p = np.array([0.0, 0.4979, 0.498, 0.4999, THRESHOLD, np.nextafter(np.float32(0.5), 1), 0.5004, 0.502, 1.0],
                 np.float32)
    np.testing.assert_array_equal(decisions(encode(p, encoding), encoding), p > THRESHOLD)


def _copy(preds: Path, tmp_path: Path, name: str) -> Path:
    copy = tmp_path / name
    shutil.copytree(preds, copy)
    return copy


@pytest.fixture(scope="module")
def binary_predictions(checkpoint: Path, shard_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _predict(checkpoint, shard_root, tmp_path_factory.mktemp("binary") / "preds.zarr", "binary")


def test_binary_predictions_score_without_a_logit_spread(binary_predictions, shard_root, evaluated) -> None:
    report = score(binary_predictions, shard_root / "session_04")
    assert report.metrics["logit_spread"] is None and "logit_spread is null" in report.notes[0]
    assert report.to_dict()["metrics"] == {**evaluated, "logit_spread": None}


def test_predictions_of_other_frames_are_refused_naming_the_first(binary_predictions, shard_root,
                                                                    tmp_path) -> None:
    session_dir = shard_root / "session_04"
    stamp = _copy(binary_predictions, tmp_path, "stamp.zarr")
    zarr.open_group(stamp, mode="r+")["stamp_ns"][3] += 1
    with pytest.raises(FormatError, match=r"row 3 \(scene '.+' frame 3\) has stamp_ns \d+, the targets' frame has"):
        score(stamp, session_dir)

    extra = _copy(binary_predictions, tmp_path, "extra.zarr")
    zarr.open_group(extra, mode="r+")["frame_index"][9] = 999
    with pytest.raises(FormatError, match=r"row 9 is scene '.+' frame 999, which the targets .* do not have"):
        score(extra, session_dir)

    other = _copy(binary_predictions, tmp_path, "session.zarr")
    zarr.open_group(other, mode="r+").attrs["session"] = 5
    with pytest.raises(FormatError, match="predictions of session 5, the targets in .* are session 4"):
        score(other, session_dir)

    grid = _copy(binary_predictions, tmp_path, "grid.zarr")
    group = zarr.open_group(grid, mode="r+")
    group.attrs["grid"] = {**group.attrs["grid"], "x_max": 9.0}
    with pytest.raises(FormatError, match=r"occupancy has shape \(10, 100, 150\), the grid of attrs.grid needs"):
        score(grid, session_dir)

    with pytest.raises(FormatError, match="no predictions store here"):
        score(tmp_path / "nothing.zarr", session_dir)


def test_missing_frames_are_an_error_unless_allowed(binary_predictions, shard_root, tmp_path) -> None:
    session_dir = shard_root / "session_04"
    missing = _copy(binary_predictions, tmp_path, "missing.zarr")
    group = zarr.open_group(missing, mode="r+")
    group["frame_index"][0] = 999  # frame 0 is now missing, and 999 unknown: make it a duplicate instead
    group["frame_index"][0] = group["frame_index"][1]
    with pytest.raises(FormatError, match="rows 0 and 1 are both scene"):
        score(missing, session_dir)
    # Drop frame 0: rewrite the store without its first row.
    fewer = tmp_path / "fewer.zarr"
    source = zarr.open_group(binary_predictions, mode="r")
    out = zarr.open_group(fewer, mode="w", zarr_format=3)
    out.attrs.update(dict(source.attrs))
    for name in ("occupancy", "scene_index", "frame_index", "stamp_ns"):
        out.create_array(name, data=np.asarray(source[name][1:]))
    with pytest.raises(FormatError, match="1 of 10 target frames have no prediction, the first scene .* frame 0; "
                                          "pass --allow-missing"):
        score(fewer, session_dir)
    report = score(fewer, session_dir, allow_missing=True)
    assert report.metrics["frames"] == 10
    assert any("1 of 10 frames have no prediction: scored as all-free" in note for note in report.notes)


def _docs_example() -> str:
    text = DOCS.read_text()
    section = text[text.index("## Writing predictions without aquabev"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_docs_numpy_writer_scores_without_aquabev_or_torch(shard_root, tmp_path) -> None:
    code = _docs_example().replace('"data/targets/session_04"', repr(str(shard_root / "session_04")))
    guard = "import sys\nsys.modules['torch'] = None\nsys.modules['aquabev'] = None\n"
    subprocess.run([sys.executable, "-c", guard + code], cwd=tmp_path, check=True, timeout=120)
    report = score(tmp_path / "my_predictions.zarr", shard_root / "session_04")
    assert report.metrics["frames"] == 10 and report.producer == {"model": "my model"}
    assert report.metrics["logit_spread"] > 0 and not report.notes
