"""Every bundled config resolves to the values, builds the network and computes the logits that
``tests/model/data/golden_configs.json`` recorded (``helpers.model_golden`` says what and how):
a refactor of the config or the model code that passes this changed no config's meaning."""

from __future__ import annotations

import pytest
from helpers.model_golden import (
    compare_numbers,
    compare_state_dicts,
    golden_config,
    output_summary,
    random_network,
    read_golden,
    state_dict_summary,
)

from aquabev.config import bundled_configs, load_config

GOLDEN = read_golden()
REGENERATE = "if the change is intended, regenerate: PYTHONPATH=tests python -m helpers.model_golden --write"


def test_the_golden_file_covers_every_bundled_config() -> None:
    assert sorted(GOLDEN["configs"]) == bundled_configs()


@pytest.mark.parametrize("name", bundled_configs())
def test_config_resolves_to_its_golden_values(name: str) -> None:
    """Recorded in the flat layout of checkpoint version 2, read as old checkpoints are: the
    shared keys and the variant's own table must match, the other variants' keys are gone."""
    assert load_config(name).to_dict() == golden_config(GOLDEN, name), f"{name}: resolved values changed; {REGENERATE}"


@pytest.mark.parametrize("name", bundled_configs())
def test_config_builds_its_golden_network(name: str) -> None:
    expected = GOLDEN["configs"][name]
    model = random_network(name)
    problems = compare_state_dicts(expected["state_dict"], state_dict_summary(model))
    assert not problems, f"{name}: state_dict differs: " + "; ".join(problems) + f"; {REGENERATE}"
    problems = compare_numbers(expected["outputs"], output_summary(model), "outputs")
    assert not problems, (f"{name}: outputs differ (torch {GOLDEN['torch']}, timm {GOLDEN['timm']} wrote the "
                          f"file): " + "; ".join(problems[:8]) + f"; {REGENERATE}")
