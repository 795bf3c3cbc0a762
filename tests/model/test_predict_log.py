"""``aquabev predict --log``: a simulated raw log predicted into an MCAP that the mcap library
reads back, one prediction grid per frame with a camera, equal to round(100 p) of
``predict --shards`` on the same frames; the Foxglove layout names only topics the file has."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from aquabev.checkpoint import save_checkpoint
from aquabev.cli import main
from aquabev.config import load_config
from aquabev.model.registry import build_model
from aquabev.predict_log import TOPIC_COMPARISON, TOPIC_PREDICTION, TOPIC_VISIBLE_IOU
from uscenes_tools.build import build_session
from uscenes_tools.sim.params import SynthParams
from uscenes_tools.sim.synth import synthesize
from uscenes_tools.store import TargetsReader

LAYOUT = Path(__file__).resolve().parents[2] / "docs" / "foxglove" / "aquabev_predictions.json"
SMALL = ['model.pretrained="none"', "data.image_height=32", "data.image_width=56", "train.eval_batch_size=4"]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """One 3-s scene of session 4 from the simulator (MCAP) and its built session."""
    root = tmp_path_factory.mktemp("predict_log")
    synthesize(root / "raw", SynthParams(sessions=(4,), scenes_per_session=1, seconds=3.0, width=160,
                                         height=96, seed=3), progress=False)
    build_session(4, root / "raw", root / "targets", workers=1)
    log = next((root / "raw" / "session_04").glob("*.mcap"))
    return log, root / "targets"


def _checkpoint(config: str, grid, polar, path: Path) -> Path:
    """A random-init model whose output bias mixes occupied and free predictions."""
    torch.manual_seed(0)
    cfg = load_config(config, SMALL)
    model = build_model(cfg.model, grid, polar, cfg.data.image_size)
    model.init_from_prior(torch.from_numpy(np.random.default_rng(0).uniform(0.3, 0.7, grid.shape)).float())
    save_checkpoint(path, model, cfg, epoch=0)
    return path


def _messages(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with path.open("rb") as f:
        for _, channel, message, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            out.setdefault(channel.topic, []).append((message.log_time, decoded))
    return out


def _layout_topics(layout: dict) -> set[str]:
    topics = set()
    for panel in layout["configById"].values():
        topics |= set(panel.get("topics", {}))
        if "imageMode" in panel:
            topics.add(panel["imageMode"]["imageTopic"])
        topics |= {path["value"].split(".")[0] for path in panel.get("paths", [])}
    return topics


@pytest.mark.parametrize("config", ["tiny", "tiny_monoscene"])  # calibration free, and projecting
def test_predict_log_writes_the_grids_of_predict_shards(config: str, recorded, tmp_path: Path) -> None:
    log, targets = recorded
    session = TargetsReader(targets / "session_04")
    ckpt = _checkpoint(config, session.grid, session.polar, tmp_path / "model.pt")
    out = tmp_path / "predictions.mcap"
    main(["predict", "--checkpoint", str(ckpt), "--log", str(log), "--targets", str(targets / "session_04"),
          "--out", str(out), "--no-progress"])
    main(["predict", "--checkpoint", str(ckpt), "--shards", str(targets), "--session", "4", "--encoding",
          "float32", "--out", str(tmp_path / "preds.zarr"), "--workers", "0", "--no-progress"])
    messages = _messages(out)
    grids = messages[TOPIC_PREDICTION]
    assert len(grids) == len(messages["/uscenes/camera/image"]) >= len(session)  # every frame with a camera
    probabilities = np.asarray(zarr.open_group(tmp_path / "preds.zarr", mode="r")["occupancy"][...])
    valid = session.sector
    by_stamp = {t: decoded for t, decoded in grids}
    nx, ny = session.grid.shape
    for row in range(len(session)):
        stamp = int(session.index.column("log_time_ns")[row].as_py())
        msg = by_stamp[stamp]
        assert (msg.info.width, msg.info.height) == (nx, ny) and msg.header.frame_id == "uscenes_ref"
        cells = np.asarray(msg.data, dtype=np.int8).reshape(ny, nx).T
        expected = np.where(valid, np.rint(100 * probabilities[row]), -1)
        np.testing.assert_array_equal(cells, expected)
    # Against the targets: one comparison image and one Visible IoU per frame with targets.
    assert len(messages[TOPIC_COMPARISON]) == len(messages[TOPIC_VISIBLE_IOU]) == len(session)
    assert all(0.0 <= m.data <= 1.0 for _, m in messages[TOPIC_VISIBLE_IOU] if not np.isnan(m.data))
    assert {"/tf", "/tf_static", "/uscenes/target/grid", "/uscenes/camera/camera_info"} <= set(messages)
    # The Foxglove layout of the docs opens only topics the file has.
    layout_topics = _layout_topics(json.loads(LAYOUT.read_text()))
    assert len(layout_topics) >= 5 and layout_topics <= set(messages)
