"""A fixed fallback to the prior, chosen on validation: logits ``g * model + (1 - g) * prior``.

For each trained model, the blend weight ``g`` (one for the whole map, and one per range band)
is chosen on the validation session alone (highest Visible IoU; ties go to the larger ``g``),
and the test session is then scored at the chosen weight, and at every weight as a diagnostic
of the protocol (it looks at the test session, and chooses nothing). ``g = 1`` is the model,
``g = 0`` the prior (its logits carry its own threshold, so the 0.5 decision is the prior's).

    python benchmarks/prior_blend.py --shards DATA/targets --prior RUNS/prior/seed_0/run \\
        --models RUNS/tiny_pretrained/seed_{0,1,2}/run --out OUT.json

``--val-water S`` adds an out-of-domain validation: the validation session re-imaged through
murkier water (``aquabev.water.water_augment`` at strength ``S``, seeded, the same water for
every model), its targets untouched, and a second choice of ``g`` by its Visible IoU. It is
built from the validation session alone; the test session still chooses nothing.

Metrics as ``aquabev eval`` computes them (``MetricAccumulator``, threshold 0.5); the valid
cells are the model's. ``--figure`` draws validation and test Visible / Observed IoU against
``g`` for the runs of one or more earlier outputs:

    python benchmarks/prior_blend.py --plot OUT1.json OUT2.json --figure docs/img/robust_blend.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from aquabev.checkpoint import load_model
from aquabev.data import ShardDataset, batch_geometry, sequential_batches
from aquabev.metrics import THRESHOLD, MetricAccumulator, band_masks
from aquabev.water import water_augment
from uscenes_tools.targets_format import encode_cells

WEIGHTS = tuple(np.round(np.linspace(0.0, 1.0, 11), 2))
KEYS = ("visible_iou", "observed_iou", "near_iou", "mid_iou", "far_iou")


def session_logits(run: Path, shards: Path, session: int, water: float = 0.0,
                   water_seed: int = 0) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """(N, X, Y) float32 logits of ``run/best.pt`` on a session, its targets, its valid cells;
    with ``water`` > 0 the images first go through ``water_augment`` (a generator seeded with
    ``water_seed``, fresh per call, so every model sees the same water)."""
    generator = torch.Generator().manual_seed(water_seed)
    model, cfg, _ = load_model(run / "best.pt", torch.device("cpu"))
    ds = ShardDataset(shards, [session], cfg.data.image_size)
    loader = DataLoader(ds, batch_sampler=sequential_batches(list(range(len(ds))), 32), num_workers=0)
    logits, targets = [], {"occupied": [], "observed": [], "visible": []}
    model.eval()
    with torch.inference_mode():
        for batch in loader:
            images, geometry = batch["image"].float(), batch_geometry(batch, torch.device("cpu"))
            if water > 0:
                images = water_augment(images, geometry, water, generator)
            logits.append(model(images, geometry).logits.float().numpy())
            for key in targets:
                targets[key].append(batch[key].numpy())
    valid = model.valid.cpu().numpy() & ds.sector
    return np.concatenate(logits), {k: np.concatenate(v) for k, v in targets.items()}, valid


def prior_logits(run: Path) -> np.ndarray:
    """(X, Y) logits of the prior ``run/best.pt``: one map for every frame, whatever its image."""
    model, cfg, _ = load_model(run / "best.pt", torch.device("cpu"))
    with torch.inference_mode():
        return model(torch.zeros(1, 3, *cfg.data.image_size)).logits[0].float().numpy()


def scores(logits: np.ndarray, targets: dict[str, np.ndarray], valid: np.ndarray, grid) -> dict[str, float]:
    acc = MetricAccumulator(grid)
    for k in range(len(logits)):
        observed = targets["observed"][k]
        acc.update(logits[k] > np.log(THRESHOLD / (1 - THRESHOLD)), encode_cells(targets["occupied"][k], observed),
                   observed, targets["visible"][k], valid)
    summary = acc.summary()
    return {key: 100 * summary[key] for key in KEYS}


def best_weight(by_weight: dict[str, dict[str, float]], key: str = "visible_iou") -> float:
    """The weight of the highest ``key`` (rounded, so that float noise does not decide); ties go
    to the larger weight, the model's side."""
    return float(max(WEIGHTS, key=lambda w: (round(by_weight[str(w)][key], 6), w)))


def blended(model: np.ndarray, prior: np.ndarray, weight: np.ndarray) -> np.ndarray:
    return weight * model + (1 - weight) * prior


def per_band_weights(choice: dict[str, float], bands: dict[str, np.ndarray]) -> np.ndarray:
    """An (X, Y) weight map from one weight per range band (cells outside every band: 1)."""
    out = np.ones(next(iter(bands.values())).shape, np.float32)
    for name, mask in bands.items():
        out[mask] = choice[name]
    return out


def figure(outputs: list[Path], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [run for out in outputs for run in json.loads(out.read_text())]
    cols = min(4, len(runs))
    rows = -(-len(runs) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.8 * cols, 2.6 * rows), sharex=True, squeeze=False)
    for ax in axes.flat[len(runs):]:
        ax.axis("off")
    for ax, run in zip(axes.flat, runs):  # noqa: B905 (the spare axes are off)
        weights = [float(w) for w in run["by_weight"]["val"]]
        for split, style in (("val", "--"), ("test", "-")):
            for key, colour in (("visible_iou", "tab:blue"), ("observed_iou", "tab:orange")):
                values = [run["by_weight"][split][w][key] for w in run["by_weight"][split]]
                ax.plot(weights, np.array(values) - values[0], style, color=colour,
                        label=f"{split} {key.split('_')[0]}")
        ax.axhline(0, color="grey", lw=0.6)
        ax.axvline(run["chosen_weight"], color="black", lw=0.8, ls=":")
        parts = Path(run["run"]).parts
        ax.set_title(f"{parts[-5] if len(parts) >= 5 else ''}\n{parts[-3]} {parts[-2]}", fontsize=7)
        ax.set_xlabel("g (1 = model, 0 = prior)", fontsize=7)
        ax.tick_params(labelsize=6)
    for row in axes:
        row[0].set_ylabel("IoU minus the prior's (points)", fontsize=7)
    axes[0][0].legend(fontsize=5)
    fig.tight_layout()
    fig.savefig(path, dpi=130)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--shards", type=Path)
    p.add_argument("--prior", type=Path, help="the prior's run directory (best.pt)")
    p.add_argument("--models", type=Path, nargs="+", help="run directories (best.pt)")
    p.add_argument("--val-session", type=int, default=5)
    p.add_argument("--test-session", type=int, default=4)
    p.add_argument("--val-water", type=float, default=0.0,
                   help="also score the validation session through murkier water of this strength (0: off)")
    p.add_argument("--val-water-seed", type=int, default=0)
    p.add_argument("--out", type=Path, help="JSON of every score")
    p.add_argument("--plot", type=Path, nargs="+", help="earlier --out files to draw (no evaluation)")
    p.add_argument("--figure", type=Path, help="with --plot: the PNG to write")
    args = p.parse_args(argv)
    if args.plot:
        if args.figure is None:
            p.error("--plot needs --figure")
        figure(args.plot, args.figure)
        return 0
    if not (args.shards and args.prior and args.models and args.out):
        p.error("--shards, --prior, --models and --out are required (or --plot)")
    torch.set_num_threads(1)
    sessions = {"val": args.val_session, "test": args.test_session}
    grid = ShardDataset(args.shards, [args.val_session], (64, 64)).grid
    bands = {name: mask for name, mask in band_masks(grid).items() if name in ("near", "mid", "far")}
    prior = prior_logits(args.prior)
    results = []
    for run in args.models:
        data = {split: session_logits(run, args.shards, s) for split, s in sessions.items()}
        if args.val_water > 0:
            data["val_water"] = session_logits(run, args.shards, args.val_session, args.val_water, args.val_water_seed)
        table = {split: {str(w): scores(blended(logits, prior, w), targets, valid, grid)
                         for w in WEIGHTS} for split, (logits, targets, valid) in data.items()}
        val = table["val"]
        g = best_weight(val)
        band_choice = {name: best_weight(val, f"{name}_iou") for name in bands}
        weight_map = per_band_weights(band_choice, bands)
        banded = {split: scores(blended(logits, prior, weight_map), targets, valid, grid)
                  for split, (logits, targets, valid) in data.items() if split in sessions}
        result = {"run": str(run), "chosen_weight": g, "chosen_band_weights": band_choice,
                  "by_weight": table, "band_weights": banded}
        if "val_water" in table:
            result["chosen_weight_water"] = best_weight(table["val_water"])
            result["val_water_strength"] = args.val_water
        results.append(result)
        print(f"{run}: g = {g} (val Vis {val[str(g)]['visible_iou']:.2f}); test at g: "
              + ", ".join(f"{k} {table['test'][str(g)][k]:.2f}" for k in KEYS)
              + f"; model alone: test Vis {table['test']['1.0']['visible_iou']:.2f} Obs {table['test']['1.0']['observed_iou']:.2f}"
              + f" Far {table['test']['1.0']['far_iou']:.2f}; per band {band_choice}: test "
              + ", ".join(f"{k} {banded['test'][k]:.2f}" for k in KEYS), flush=True)
        if "chosen_weight_water" in result:
            gw = str(result["chosen_weight_water"])
            print(f"  murky validation: model alone Vis {table['val_water']['1.0']['visible_iou']:.2f}; g = {gw}"
                  f" (Vis {table['val_water'][gw]['visible_iou']:.2f}); test at g: "
                  + ", ".join(f"{k} {table['test'][gw][k]:.2f}" for k in KEYS), flush=True)
    args.out.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
