"""Train and evaluate a list of variants x seeds under one protocol; tabulate mean ± std.

Layout under ``out``::

    <entry>/seed_<s>/run/       the training run (best.pt, last.pt, metrics.csv, ...)
    <entry>/seed_<s>/eval/      ``aquabev eval`` output on the test sessions
    results.json                every entry x seed: test metrics, validation Visible IoU, params
    table.md, table.tex         one row per entry, mean and sample std over seeds

Entries are configs (Table 2: the ablation variants) or, with ``encoders``, one config with
its encoder replaced (Table 3: the encoder study, with parameter counts and validation IoU).
Finished pieces are reused, so an interrupted benchmark continues where it stopped.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .checkpoint import load_model
from .config import load_config
from .evaluate import EvalReport, evaluate, json_safe
from .model.aquabev import VARIANTS
from .tables import ENCODER_COLUMNS, METRIC_COLUMNS, results_table
from .train import train

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class BenchEntry:
    name: str  # directory name under out
    label: str  # table row label
    config: str  # bundled config name or TOML path
    overrides: tuple[str, ...] = ()


def config_entries(configs: Sequence[str], overrides: Sequence[str] = ()) -> list[BenchEntry]:
    """One entry per config, labelled with its variant's table label."""
    entries = []
    for name in configs:
        cfg = load_config(name, list(overrides))
        entries.append(BenchEntry(Path(name).stem, VARIANTS[cfg.model.variant].label, name, tuple(overrides)))
    return entries


def encoder_entries(config: str, encoders: Sequence[str], overrides: Sequence[str] = ()) -> list[BenchEntry]:
    """One entry per encoder of the encoder study, on top of ``config``."""
    return [BenchEntry(f"{Path(config).stem}-{enc}", enc, config, (*overrides, f'model.encoder="{enc}"'))
            for enc in encoders]


def run_entry(entry: BenchEntry, seed: int, shards: Path, out: Path, device: str | None,
              sessions: Sequence[int] | None, progress: bool) -> dict[str, Any]:
    """Train (or resume) and evaluate one entry at one seed; returns its result record."""
    where = out / entry.name / f"seed_{seed}"
    metrics_path = where / "eval" / "metrics.json"
    if not metrics_path.exists():
        cfg = load_config(entry.config, [*entry.overrides, f"train.seed={seed}"])
        best = train(cfg, shards, where / "run", device=device, resume=True, progress=progress)
        evaluate(best, shards, sessions, where / "eval", device=device, num_workers=cfg.data.num_workers)
    report = EvalReport.from_dict(json.loads(metrics_path.read_text()))
    model, _, payload = load_model(where / "run" / "best.pt")
    val = payload.get("val_metrics") or {}
    return {"entry": entry.name, "label": entry.label, "seed": seed, **report.metrics,
            "val_visible_iou": val.get("visible_iou"),
            "params_m": sum(p.numel() for p in model.parameters()) / 1e6}


def benchmark(shards: Path, entries: Sequence[BenchEntry], seeds: Sequence[int], out: Path,
              device: str | None = None, sessions: Sequence[int] | None = None,
              table: str = "metrics", progress: bool = True) -> Path:
    """Run every entry x seed, write ``results.json`` and the table; returns ``table.md``."""
    out.mkdir(parents=True, exist_ok=True)
    records = []
    for entry in entries:
        for seed in seeds:
            log.info("benchmark: %s seed %d", entry.name, seed)
            records.append(run_entry(entry, seed, shards, out, device, sessions, progress))
            (out / "results.json").write_text(json.dumps(json_safe(records), indent=2) + "\n")
    rows = [(entry.label, _by_metric([r for r in records if r["entry"] == entry.name])) for entry in entries]
    columns = ENCODER_COLUMNS if table == "encoders" else METRIC_COLUMNS
    caption = f"Test sessions {list(sessions) if sessions else 'of the config'}; mean ± sample std over seeds {list(seeds)}"
    markdown, latex = results_table(rows, columns, caption)
    (out / "table.md").write_text(markdown)
    (out / "table.tex").write_text(latex)
    return out / "table.md"


def _by_metric(records: Sequence[dict[str, Any]]) -> dict[str, list[float]]:
    keys = {k for r in records for k, v in r.items() if isinstance(v, int | float) and k != "seed"}
    return {k: [float("nan") if r.get(k) is None else float(r[k]) for r in records] for k in keys}
