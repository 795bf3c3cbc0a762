"""The golden file of every bundled config: what it resolves to, the network it builds and what
that network computes, so that a refactor of the config or the model code can prove it changed
nothing (``tests/model/test_golden_configs.py`` compares).

Per config (``aquabev/configs/<name>.toml``) the file holds:

- ``config``: the resolved values, ``ExperimentConfig.to_dict()``, in the layout of checkpoint
  version ``config_version`` (2 where the file does not say: the flat ``[model]`` table); the
  test reads them with ``aquabev.checkpoint.upgrade_model_table``, as old checkpoints are read;
- ``state_dict``: the number of tensors, elements and parameters, the sha256 of the sorted
  ``"key shape"`` lines, and the same hash per module group (the key up to its third
  component), so that a mismatch names the groups that changed;
- ``outputs``: statistics and seeded samples of the logits (and of the polar logits and the
  auxiliary outputs where a variant has them) and the loss parts on a fixed target.

The network is built with random weights (``pretrained = "none"``: nothing is downloaded) after
``torch.manual_seed(SEED)``, for ``GRID`` (50 x 75 cells, a quarter of the shards' grid: the
paper-scale volumes then fit the test's time) and the default polar sector, at ``INPUT``, the
tiny configs' own input size. The paper-scale configs' 256 x 448 would cost fourteen ConvNeXt-B
forwards of seconds each; their weights do not depend on the input size (``write`` checks that).

Regenerate (only when a change of the numbers is intended, e.g. a torch or timm upgrade), from
the repository root::

    PYTHONPATH=tests python -m helpers.model_golden --write
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import sys
from pathlib import Path
from typing import Any

import timm
import torch

from aquabev.checkpoint import VERSION, upgrade_model_table
from aquabev.config import bundled_configs, load_config
from aquabev.geometry import synthetic_geometry
from aquabev.model.registry import build_model
from uscenes_tools.config import GridConfig, PolarConfig

GOLDEN = Path(__file__).resolve().parents[1] / "model" / "data" / "golden_configs.json"
GRID, POLAR = GridConfig(resolution=0.2), PolarConfig()
INPUT = (64, 112)
SEED, IMAGE_SEED, TARGET_SEED, SAMPLE_SEED = 0, 1, 2, 3
SAMPLES = 16
TOLERANCE = 1e-4  # absolute and relative: float summation order differs between CPUs
GROUP_DEPTH = 3


def _round(x: float) -> float:
    return float(f"{x:.7g}")  # 7 digits: well inside TOLERANCE, and a small file


def _sha(lines: list[str]) -> str:
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()


def state_dict_summary(model: torch.nn.Module) -> dict[str, Any]:
    state = model.state_dict()
    lines = sorted(f"{k} {list(v.shape)}" for k, v in state.items())
    groups: dict[str, list[str]] = {}
    for line in lines:
        key = line.split(" ")[0]
        groups.setdefault(".".join(key.split(".")[:-1][:GROUP_DEPTH]) or key, []).append(line)
    return {"tensors": len(state), "elements": sum(v.numel() for v in state.values()),
            "parameters": sum(p.numel() for p in model.parameters()), "sha256": _sha(lines),
            "groups": {g: f"{len(ls)}:{_sha(ls)[:12]}" for g, ls in sorted(groups.items())}}


def tensor_summary(t: torch.Tensor) -> dict[str, Any]:
    x = t.detach().double().flatten()
    g = torch.Generator().manual_seed(SAMPLE_SEED)
    picks = torch.randint(0, x.numel(), (min(SAMPLES, x.numel()),), generator=g)
    return {"shape": list(t.shape), "mean": _round(x.mean()), "std": _round(x.std()) if x.numel() > 1 else 0.0,
            "min": _round(x.min()), "max": _round(x.max()), "samples": [_round(v) for v in x[picks]]}


def output_summary(model: torch.nn.Module) -> dict[str, Any]:
    images = torch.rand(1, 3, *INPUT, generator=torch.Generator().manual_seed(IMAGE_SEED)) * 255
    target = (torch.rand(1, *GRID.shape, generator=torch.Generator().manual_seed(TARGET_SEED)) > 0.8).float()
    with torch.no_grad():
        out = model(images, synthetic_geometry(1, INPUT))
        loss = model.loss(out, target, torch.ones_like(target))
    summary = {"logits": tensor_summary(out.logits), "valid_cells": int(model.valid.sum()),
               "loss": {k: _round(v) for k, v in sorted(loss.items())}}
    if out.polar_logits is not None:
        summary["polar_logits"] = tensor_summary(out.polar_logits)
    for name, value in sorted((out.aux or {}).items()):
        summary[f"aux.{name}"] = tensor_summary(value)
    return summary


def random_network(name: str, image_size: tuple[int, int] = INPUT) -> torch.nn.Module:
    """The network of config ``name`` with its seeded random init, in eval mode."""
    cfg = load_config(name)
    torch.manual_seed(SEED)
    return build_model(dataclasses.replace(cfg.model, pretrained="none"), GRID, POLAR, image_size).eval()


def describe(name: str) -> dict[str, Any]:
    model = random_network(name)
    return {"config": load_config(name).to_dict(), "state_dict": state_dict_summary(model),
            "outputs": output_summary(model)}


def read_golden() -> dict[str, Any]:
    return json.loads(GOLDEN.read_text())


def golden_config(golden: dict[str, Any], name: str) -> dict[str, Any]:
    """The resolved values of config ``name`` that ``golden`` recorded, in today's layout."""
    config = golden["configs"][name]["config"]
    return {**config, "model": upgrade_model_table(config["model"], golden.get("config_version", 2))}


def _close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=TOLERANCE, abs_tol=TOLERANCE)


def compare_numbers(expected: Any, actual: Any, where: str) -> list[str]:
    """Differences between two JSON trees of numbers (within ``TOLERANCE``), each naming its path."""
    if isinstance(expected, dict) and isinstance(actual, dict):
        out = [f"{where}.{k}: missing" for k in sorted(set(expected) - set(actual))]
        out += [f"{where}.{k}: unexpected" for k in sorted(set(actual) - set(expected))]
        for k in sorted(set(expected) & set(actual)):
            out += compare_numbers(expected[k], actual[k], f"{where}.{k}")
        return out
    if isinstance(expected, list) and isinstance(actual, list) and len(expected) == len(actual):
        return [d for i, (e, a) in enumerate(zip(expected, actual, strict=True))
                for d in compare_numbers(e, a, f"{where}[{i}]")]
    if isinstance(expected, float) and isinstance(actual, int | float) and _close(expected, actual):
        return []
    return [] if expected == actual else [f"{where}: expected {expected!r}, got {actual!r}"]


def compare_state_dicts(expected: dict[str, Any], actual: dict[str, Any]) -> list[str]:
    """Differences of two ``state_dict_summary``s, naming the module groups that changed."""
    if expected == actual:
        return []
    out = [f"{k}: expected {expected[k]}, got {actual.get(k)}" for k in ("tensors", "elements", "parameters")
           if expected[k] != actual.get(k)]
    e, a = expected["groups"], actual.get("groups", {})
    changed = [g for g in sorted(set(e) & set(a)) if e[g] != a[g]]
    for label, names in (("changed", changed), ("missing", sorted(set(e) - set(a))),
                         ("new", sorted(set(a) - set(e)))):
        if names:
            out.append(f"key/shape groups {label}: {', '.join(names)}")
    return out or ["sha256 of the key/shape lines differs"]


def write(names: list[str]) -> None:
    golden = {"torch": torch.__version__, "timm": timm.__version__, "grid": dataclasses.asdict(GRID),
              "input": list(INPUT), "config_version": VERSION, "configs": {}}
    for name in names:
        cfg = load_config(name)
        with torch.device("meta"):  # keys and shapes at the config's own input size, no init cost
            full = build_model(dataclasses.replace(cfg.model, pretrained="none"), GRID, POLAR, cfg.data.image_size)
        record = describe(name)
        if state_dict_summary(full) != record["state_dict"]:
            raise SystemExit(f"{name}: its weights depend on the input size; the golden input {INPUT} cannot stand "
                             f"in for {cfg.data.image_size}")
        golden["configs"][name] = record
        print(f"{name}: {record['state_dict']['tensors']} tensors, logits mean "
              f"{record['outputs']['logits']['mean']}", flush=True)
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    GOLDEN.write_text(json.dumps(golden, indent=1, sort_keys=True) + "\n")
    print(f"wrote {GOLDEN} ({GOLDEN.stat().st_size / 1024:.0f} KiB)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--write", action="store_true", help="rewrite the golden file from this code")
    args = parser.parse_args(argv)
    if not args.write:
        parser.error("nothing to do: the test compares (pytest tests/model/test_golden_configs.py); --write rewrites")
    torch.set_num_threads(1)  # one summation order, whatever the machine
    write(bundled_configs())
    return 0


if __name__ == "__main__":
    sys.exit(main())
