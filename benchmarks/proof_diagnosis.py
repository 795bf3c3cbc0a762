"""Where and when a model falls below the prior (issue 24): per range band, per frame, against
the image's visibility, per session; and, where a run kept every epoch's checkpoint
(``train.save_every_epoch``), the gap between validation (as the selection saw it, from
``RUN/metrics.jsonl``) and test per epoch.

The per-epoch test scores look at the test session: they are a diagnostic of the protocol, never
used to select anything.

    python benchmarks/proof_diagnosis.py --shards data/targets --prior runs/proof/prior/seed_0/run \\
        --models runs/proof/tiny_pretrained/seed_{0,1,2}/run --out runs/diagnosis --figure docs/img/diag.png

Per frame visibility, from the image alone (the RGB frame decoded at 128 x 224):

- ``contrast``: RMS contrast of the luminance, std / mean, over the image;
- ``far_contrast``: the same over the image's upper half (the far range lies near the horizon);
- ``dark_channel``: the mean of He et al.'s dark channel (min over colour and a 7 x 7 patch,
  of the image divided by its own 99th percentile): near 0 in clear water, high in haze.

Writes ``OUT/visibility.parquet`` (every frame of every session), ``OUT/frames_<name>_s<N>.parquet``
(per-frame metrics of every checkpoint on the test and validation sessions, and the mean gate
per band for gated models), ``OUT/diagnosis.md`` (tables) and the figure.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import torch
from torch.utils.data import DataLoader

from aquabev.checkpoint import load_model
from aquabev.data import ShardDataset, batch_geometry, sequential_batches
from aquabev.evaluate import pick_device
from aquabev.metrics import FORWARD_BANDS, THRESHOLD, MetricAccumulator, band_masks, iou
from aquabev.model.encoder import LUMA
from aquabev.train import metrics_by_epoch
from uscenes_tools.targets_format import encode_cells

VIS_SIZE = (128, 224)
BANDS = ("visible", "observed", *FORWARD_BANDS)


def visibility(shards: Path, sessions: list[int]) -> pd.DataFrame:
    rows = []
    for s in sessions:
        ds = ShardDataset(shards, [s], VIS_SIZE)
        loader = DataLoader(ds, batch_sampler=sequential_batches(list(range(len(ds))), 64), num_workers=0)
        for batch in loader:
            images = batch["image"].permute(0, 2, 3, 1).numpy().astype(np.float32)
            for k, img in enumerate(images):
                lum = img @ np.array(LUMA, np.float32)
                top = lum[: lum.shape[0] // 2]
                scaled = img / max(float(np.percentile(img, 99)), 1.0)
                dark = cv2.erode(scaled.min(axis=2), np.ones((7, 7), np.uint8))
                rows.append({"session": s, "row": int(batch["row"][k]),
                             "contrast": float(lum.std() / max(lum.mean(), 1e-3)),
                             "far_contrast": float(top.std() / max(top.mean(), 1e-3)),
                             "dark_channel": float(dark.mean()), "brightness": float(lum.mean())})
    return pd.DataFrame(rows)


def frame_metrics(checkpoint: Path, shards: Path, session: int, device: torch.device,
                  gate_map: Path | None = None) -> pd.DataFrame:
    """Per frame TP / FP / FN per region (as ``aquabev eval``), plus the mean gate per band; for
    a gated model the mean gate map over the session goes to ``gate_map`` (``.npy``)."""
    model, cfg, _ = load_model(checkpoint, device)
    ds = ShardDataset(shards, [session], cfg.data.image_size)
    valid = model.valid.cpu().numpy() & ds.sector
    bands = band_masks(ds.grid)
    acc = MetricAccumulator(ds.grid)
    rows = []
    gate_sum, gate_frames = np.zeros(ds.grid.shape), 0
    loader = DataLoader(ds, batch_sampler=sequential_batches(list(range(len(ds))), 32), num_workers=0)
    with torch.inference_mode():
        for batch in loader:
            out = model(batch["image"].to(device).float(), batch_geometry(batch, device))
            probs = torch.sigmoid(out.logits.float()).cpu().numpy()
            gate = None if not out.aux or "gate" not in out.aux else out.aux["gate"].float().cpu().numpy()
            if gate is not None:
                gate_sum += gate.sum(0)
                gate_frames += len(gate)
            for b in range(len(probs)):
                observed, visible = batch["observed"][b].numpy(), batch["visible"][b].numpy()
                target = encode_cells(batch["occupied"][b].numpy(), observed)
                row = acc.update(probs[b] > THRESHOLD, target, observed, visible, valid)
                row = {k: v for k, v in row.items() if k.endswith(("_tp", "_fp", "_fn"))}
                if gate is not None:
                    region = visible & valid
                    for name, mask in bands.items():
                        cells = region & mask
                        row[f"gate_{name}"] = float(gate[b][cells].mean()) if cells.any() else np.nan
                rows.append({"session": session, "row": int(batch["row"][b]), **row})
    if gate_frames and gate_map is not None:
        np.save(gate_map, np.where(valid, gate_sum / gate_frames, np.nan))
    return pd.DataFrame(rows)


def summed_iou(frames: pd.DataFrame, band: str) -> float:
    return 100 * iou(int(frames[f"{band}_tp"].sum()), int(frames[f"{band}_fp"].sum()), int(frames[f"{band}_fn"].sum()))


def frame_iou(frames: pd.DataFrame, band: str) -> np.ndarray:
    tp, fp, fn = (frames[f"{band}_{k}"].to_numpy(float) for k in ("tp", "fp", "fn"))
    union = tp + fp + fn
    return np.where(union > 0, tp / np.maximum(union, 1), np.nan)


def cached(path: Path, make) -> pd.DataFrame:
    if path.exists():
        return pd.read_parquet(path)
    frame = make()
    frame.to_parquet(path)
    return frame


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--shards", type=Path, required=True)
    p.add_argument("--prior", type=Path, required=True, help="the prior's run directory (best.pt)")
    p.add_argument("--models", type=Path, nargs="+", required=True, help="run directories (best.pt)")
    p.add_argument("--names", nargs="*", help="one label per --models (default: the run's parent dir)")
    p.add_argument("--test-session", type=int, default=4)
    p.add_argument("--val-session", type=int, default=5)
    p.add_argument("--train-sessions", default="2,3,6,7,8")
    p.add_argument("--epochs", action="store_true",
                   help="also every RUN/epochs/epoch_NNN.pt on the test session (validation: RUN/metrics.jsonl)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--figure", type=Path)
    p.add_argument("--title", default="")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    device = pick_device("cpu")
    torch.set_num_threads(max(1, torch.get_num_threads()))
    sessions = sorted({*map(int, args.train_sessions.split(",")), args.val_session, args.test_session})
    vis = cached(args.out / "visibility.parquet", lambda: visibility(args.shards, sessions))
    names = args.names or [r.parent.name if r.name == "run" else r.name for r in args.models]
    eval_sessions = (args.test_session, args.val_session)
    runs = {"prior": args.prior, **dict(zip(names, args.models, strict=True))}
    frames: dict[tuple[str, int], pd.DataFrame] = {}
    for name, run in runs.items():
        for s in eval_sessions:
            frames[name, s] = cached(args.out / f"frames_{name}_s{s}.parquet",
                                     lambda run=run, s=s, name=name: frame_metrics(
                                         run / "best.pt", args.shards, s, device, args.out / f"gate_{name}_s{s}.npy"))
    epoch_rows = []
    if args.epochs:
        for name, run in runs.items():
            # Validation as the selection saw it (RUN/metrics.jsonl: train.val_max_frames frames of
            # the validation session); the test session in full.
            logged = metrics_by_epoch(run)
            for ckpt in sorted((run / "epochs").glob("epoch_*.pt")):
                e = int(ckpt.stem.split("_")[1])
                row = {"model": name, "epoch": e}
                for band in ("visible", "observed", "far"):
                    value = logged.get(e, {}).get(f"val_{band}_iou")
                    row[f"s{args.val_session}_{band}"] = np.nan if value is None else 100 * value
                f = cached(args.out / f"frames_{name}_e{e}_s{args.test_session}.parquet",
                           lambda ckpt=ckpt: frame_metrics(ckpt, args.shards, args.test_session, device))
                for band in ("visible", "observed", "far"):
                    row[f"s{args.test_session}_{band}"] = summed_iou(f, band)
                epoch_rows.append(row)
    md = report(args, vis, frames, names, epoch_rows)
    (args.out / "diagnosis.md").write_text(md)
    print(md)
    if args.figure:
        figure(args, vis, frames, names, epoch_rows)
    return 0


def report(args, vis: pd.DataFrame, frames, names, epoch_rows) -> str:
    t, v = args.test_session, args.val_session
    lines = [f"# Diagnosis {args.title}".rstrip(), "",
             "Visibility per session (mean over frames; RMS contrast of the luminance, of its upper half, "
             "dark channel):", "",
             "| session | frames | contrast | far contrast | dark channel | brightness |", "|---|---|---|---|---|---|"]
    for s, g in vis.groupby("session"):
        role = "test" if s == t else "validation" if s == v else "train"
        lines.append(f"| {s} ({role}) | {len(g)} | {g.contrast.mean():.3f} | {g.far_contrast.mean():.3f} | "
                     f"{g.dark_channel.mean():.3f} | {g.brightness.mean():.1f} |")
    lines += ["", "IoU per region, summed over the session (model minus prior in brackets):", "",
              "| model | session | " + " | ".join(BANDS) + " |", "|---|---|" + "---|" * len(BANDS)]
    for name in ["prior", *names]:
        for s in (v, t):
            cells = []
            for band in BANDS:
                value = summed_iou(frames[name, s], band)
                delta = value - summed_iou(frames["prior", s], band)
                cells.append(f"{value:.1f}" + ("" if name == "prior" else f" ({delta:+.1f})"))
            lines.append(f"| {name} | {s} | " + " | ".join(cells) + " |")
    lines += ["", "Per frame, test session: frames where the model's Visible IoU is below the prior's, and the "
              "correlation of (model - prior) per frame with the visibility measures:", "",
              "| model | frames below prior (Visible) | (Far) | corr. contrast | corr. far contrast | corr. dark channel |",
              "|---|---|---|---|---|---|"]
    for name in names:
        for s in (t,):
            merged = _merged(frames, vis, name, s)
            below = float(np.mean(merged.delta_visible < 0)) * 100
            below_far = float(np.nanmean(merged.delta_far < 0)) * 100
            corr = [merged["delta_visible"].corr(merged[k]) for k in ("contrast", "far_contrast", "dark_channel")]
            lines.append(f"| {name} | {below:.0f} % | {below_far:.0f} % | " + " | ".join(f"{c:+.2f}" for c in corr) + " |")
    gated = [n for n in names if "gate_far" in frames[n, t]]
    if gated:
        lines += ["", "Mean gate (1: the image's answer, 0: the prior's) per band, visible cells:", "",
                  "| model | session | near | mid | far |", "|---|---|---|---|---|"]
        for name in gated:
            for s in (v, t):
                f = frames[name, s]
                lines.append(f"| {name} | {s} | " + " | ".join(f"{f[f'gate_{b}'].mean():.3f}" for b in FORWARD_BANDS) + " |")
    if epoch_rows:
        lines += ["", f"Per epoch (a diagnostic that looks at test session {t}; never used to select): "
                  "Visible / Far IoU on validation and test, and their gap:", "",
                  f"| model | epoch | val Vis. (s{v}) | test Vis. (s{t}) | gap | val Far | test Far |",
                  "|---|---|---|---|---|---|---|"]
        for r in epoch_rows:
            lines.append(f"| {r['model']} | {r['epoch']} | {r[f's{v}_visible']:.1f} | {r[f's{t}_visible']:.1f} | "
                         f"{r[f's{v}_visible'] - r[f's{t}_visible']:.1f} | {r[f's{v}_far']:.1f} | {r[f's{t}_far']:.1f} |")
    return "\n".join(lines) + "\n"


def _merged(frames, vis: pd.DataFrame, name: str, s: int) -> pd.DataFrame:
    m, p = frames[name, s], frames["prior", s]
    out = m[["session", "row"]].copy()
    for band in ("visible", "far"):
        out[f"delta_{band}"] = frame_iou(m, band) - frame_iou(p, band)
    return out.merge(vis, on=["session", "row"])


def figure(args, vis: pd.DataFrame, frames, names, epoch_rows) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, v = args.test_session, args.val_session
    ncols = 4 if epoch_rows else 3
    fig, ax = plt.subplots(1, ncols, figsize=(4.2 * ncols, 3.6))
    for s, g in vis.groupby("session"):
        colour = "C3" if s == t else "C1" if s == v else "C0"
        ax[0].hist(g.far_contrast, bins=30, histtype="step", color=colour, alpha=0.9,
                   label=f"s{s}" + (" test" if s == t else " val" if s == v else ""))
    ax[0].set_xlabel("far contrast (RMS, upper half of the image)")
    ax[0].set_ylabel("frames")
    ax[0].legend(fontsize=6, ncol=2)
    width = 0.8 / (len(names) + 1)
    bands = list(FORWARD_BANDS)
    for k, name in enumerate(["prior", *names]):
        values = [summed_iou(frames[name, t], b) for b in bands]
        ax[1].bar(np.arange(3) + k * width, values, width, label=name)
    ax[1].set_xticks(np.arange(3) + width * len(names) / 2, bands)
    ax[1].set_ylabel(f"IoU on test session {t} (%)")
    ax[1].legend(fontsize=6)
    for k, name in enumerate(names):
        for s, marker in ((t, "o"), (v, "x")):
            m = _merged(frames, vis, name, s)
            ax[2].scatter(m.far_contrast, 100 * m.delta_visible, s=3, marker=marker, color=f"C{k}", alpha=0.4,
                          label=f"{name} s{s}")
    ax[2].axhline(0, color="k", lw=0.6)
    ax[2].set_xlabel("far contrast of the frame")
    ax[2].set_ylabel("Visible IoU, model - prior (points)")
    ax[2].legend(fontsize=5, markerscale=3)
    if epoch_rows:
        df = pd.DataFrame(epoch_rows)
        for k, (name, g) in enumerate(df.groupby("model", sort=False)):
            ax[3].plot(g.epoch, g[f"s{v}_visible"], "--", color=f"C{k}", label=f"{name} val s{v}")
            ax[3].plot(g.epoch, g[f"s{t}_visible"], "-", color=f"C{k}", label=f"{name} test s{t}")
        ax[3].set_xlabel("epoch")
        ax[3].set_ylabel("Visible IoU (%)")
        ax[3].set_title("per epoch (looks at the test session)", fontsize=8)
        ax[3].legend(fontsize=5)
    if args.title:
        fig.suptitle(args.title, fontsize=9)
    fig.tight_layout()
    args.figure.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.figure, dpi=90)
    gated = [n for n in names if (args.out / f"gate_{n}_s{t}.npy").exists()]
    if gated:
        fig, ax = plt.subplots(len(gated), 2, figsize=(7, 3.2 * len(gated)), squeeze=False)
        for k, name in enumerate(gated):
            for j, s in enumerate((v, t)):
                gate = np.load(args.out / f"gate_{name}_s{s}.npy")
                im = ax[k, j].imshow(gate, origin="lower", vmin=0, vmax=1, cmap="viridis", aspect="auto")
                ax[k, j].set_title(f"{name}: mean gate, session {s}" + (" (test)" if s == t else " (validation)"),
                                   fontsize=8)
                ax[k, j].set_xlabel("y cell (lateral)")
                ax[k, j].set_ylabel("x cell (forward, 0.1 m)")
        fig.colorbar(im, ax=ax, shrink=0.7, label="gate: 1 image, 0 prior")
        fig.savefig(args.figure.with_name(args.figure.stem + "_gate.png"), dpi=90)
    (args.out / "figure.json").write_text(json.dumps({"figure": str(args.figure)}) + "\n")


if __name__ == "__main__":
    sys.exit(main())
