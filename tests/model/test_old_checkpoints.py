"""Checkpoints that older code wrote still load and compute what they computed then
(``tests/model/data/checkpoint_v2/README.md`` says how each file was made)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from aquabev.checkpoint import load_model
from aquabev.geometry import synthetic_geometry

DATA = Path(__file__).parent / "data" / "checkpoint_v2"
EXPECTED = json.loads((DATA / "expected.json").read_text())
IMAGE_SEED, TARGET_SEED = 2, 3  # the seeds the writing script used


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_version_2_checkpoint_loads_and_gives_the_recorded_logits(name: str) -> None:
    model, cfg, payload = load_model(DATA / f"{name}.pt")
    assert payload["version"] == 2 and payload["epoch"] == 7
    size = tuple(payload["model_args"]["image_size"])
    assert size == cfg.data.image_size
    images = torch.rand(1, 3, *size, generator=torch.Generator().manual_seed(IMAGE_SEED)) * 255
    shape = model.grid_spec.shape
    target = (torch.rand(1, *shape, generator=torch.Generator().manual_seed(TARGET_SEED)) > 0.8).float()
    with torch.no_grad():
        out = model(images, synthetic_geometry(1, size))
        loss = model.loss(out, target, torch.ones_like(target))
    expected = EXPECTED[name]
    torch.testing.assert_close(out.logits[0].double(), torch.tensor(expected["logits"], dtype=torch.float64),
                               rtol=1e-4, atol=1e-4)
    assert sorted(loss) == sorted(expected["loss"])
    for part, value in expected["loss"].items():
        assert float(loss[part]) == pytest.approx(value, rel=1e-4, abs=1e-4), part
