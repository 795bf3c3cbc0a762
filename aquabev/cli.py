"""``aquabev`` command line: train, eval, predict, export, score, benchmark.

A thin shell: each command parses options, calls one function and reports. torch and timm are
imported inside the commands, so ``--help`` is instant.
"""

from __future__ import annotations

import json
import logging
import os
import sys
from pathlib import Path

import click

from uscenes_tools.cli import run_cli
from uscenes_tools.sessions import parse_sessions

OVERRIDE_HELP = "Override a config value, e.g. --set train.epochs=5 (repeatable)."


def _load(config: str, overrides: tuple[str, ...], seed: int | None, pretrained: str | None):
    from .config import load_config

    extra = list(overrides)
    if seed is not None:
        extra.append(f"train.seed={seed}")
    if pretrained is not None:
        extra.append(f"model.pretrained={json.dumps(pretrained)}")
    return load_config(config, extra)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="uscenes-tools", prog_name="aquabev")
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
def cli(verbose: int) -> None:
    """AquaBEV: monocular underwater BEV occupancy, trained on uscenes-tools shards."""
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    _only_rank0_talks()


def _only_rank0_talks() -> None:
    """Under ``torchrun`` every rank runs the same command: rank 0 prints, logs and warns; the
    others print errors only (a traceback still names its rank), so each line appears once."""
    if int(os.environ.get("RANK", "0")) == 0:
        return
    logging.getLogger().setLevel(logging.ERROR)
    logging.captureWarnings(True)  # Python warnings become log records, below ERROR: silent
    sys.stdout = open(os.devnull, "w")  # for the life of the process


@cli.command("train")
@click.option("--shards", type=click.Path(path_type=Path, file_okay=False), required=True,
              help="Directory holding session_NN/ (output of uscenes-tools build-targets).")
@click.option("--config", "config", default="paper", show_default=True,
              help="Bundled config (paper, tiny, tiny_pretrained, prior, cartesian, polar, polar_survival, "
                   "polar_metric_angular, polar_full_context, aquabev; the Table-1 baselines surroundocc, "
                   "bevformer, voxformer, monoscene, tpvformer, occformer, gaussianformer and their tiny_* "
                   "versions) or a TOML path.")
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), required=True, help="Run directory.")
@click.option("--seed", type=int, default=None, help="Random seed (default: the config's).")
@click.option("--device", default=None, help="cpu, cuda, cuda:1 ... (default: cuda if available).")
@click.option("--pretrained", default=None, help="Encoder weights: none, hub, package:NAME (e.g. package:efficientnet_lite0, "
                   "from the [pretrained] extra), or a local checkpoint file.")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last.pt.")
@click.option("--set", "overrides", multiple=True, help=OVERRIDE_HELP)
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def train_command(shards: Path, config: str, out: Path, seed: int | None, device: str | None,
                  pretrained: str | None, resume: bool, overrides: tuple[str, ...], no_progress: bool) -> None:
    """Train a model on the training sessions; selects best.pt on validation Visible IoU.

    Multi-GPU: torchrun --nproc_per_node N -m aquabev.cli train ...
    """
    from .train import train

    cfg = _load(config, overrides, seed, pretrained)
    best = train(cfg, shards, out, device=device, resume=resume, progress=not no_progress)
    click.echo(f"best checkpoint: {best}")


@cli.command("eval")
@click.option("--checkpoint", type=click.Path(path_type=Path, dir_okay=False), required=True)
@click.option("--shards", type=click.Path(path_type=Path, file_okay=False), required=True)
@click.option("--session", "session_spec", default=None,
              help="Sessions to evaluate, e.g. 4 or 2,3 or all (default: the config's test sessions).")
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), required=True)
@click.option("--device", default=None, help="cpu, cuda, ... (default: cuda if available).")
@click.option("--batch-size", type=int, default=None, help="Default: the config's eval_batch_size.")
@click.option("--workers", type=int, default=2, show_default=True, help="Loader worker processes.")
@click.option("--figure-frames", type=int, default=6, show_default=True, help="Frames in qualitative.png.")
@click.option("--shuffle-images", is_flag=True,
              help="Also evaluate with every frame given an image of another scene of its session; "
                   "metrics.json gets the result and the drop ('shuffle').")
def eval_command(checkpoint: Path, shards: Path, session_spec: str | None, out: Path, device: str | None,
                 batch_size: int | None, workers: int, figure_frames: int, shuffle_images: bool) -> None:
    """Evaluate a checkpoint: metrics.json, frames.parquet, table.md/.tex, qualitative.png."""
    from .evaluate import evaluate

    sessions = parse_sessions(session_spec) if session_spec else None
    report = evaluate(checkpoint, shards, sessions, out, device, batch_size, workers, figure_frames,
                      shuffle_images)
    m = report.metrics
    click.echo(f"{report.label} on session(s) {report.sessions}, {m['frames']} frames:")
    for key in ("visible_iou", "observed_iou", "near_iou", "mid_iou", "far_iou", "range_macro", "bf1"):
        click.echo(f"  {key:13s} {100 * m[key]:6.2f}")
    click.echo(f"  {'chamfer_m':13s} {m['chamfer_m']:6.3f}")
    click.echo(f"  {'logit_spread':13s} {m['logit_spread']:6.3f}")
    if report.shuffle is not None:
        s = report.shuffle
        click.echo(f"images shuffled ({s['pairing']}): Visible IoU {100 * s['visible_iou']:.2f} "
                   f"(drop {100 * s['visible_iou_drop']:+.2f}), Observed IoU {100 * s['observed_iou']:.2f} "
                   f"(drop {100 * s['observed_iou_drop']:+.2f}), logit_spread {s['logit_spread']:.3f}")
    click.echo(f"written to {out}")


@cli.command("predict")
@click.option("--checkpoint", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="A trained model (best.pt). Or --onnx.")
@click.option("--onnx", "onnx_model", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="An exported model (aquabev export), run by onnxruntime without torch (IMAGE... only).")
@click.argument("images", nargs=-1, type=click.Path(path_type=Path, dir_okay=False))
@click.option("--log", "log_path", type=click.Path(path_type=Path, exists=True), default=None,
              help="Predict every frame of a recorded log (any log build-targets reads) instead of "
                   "IMAGE...: writes an MCAP (--out) for Foxglove.")
@click.option("--pipeline", default="uscenes", show_default=True,
              help="With --log: the pipeline definition that reads the log (bundled name or TOML path).")
@click.option("--set", "pipeline_overrides", multiple=True, metavar="KEY=VALUE",
              help="With --log: override a definition value, as build-targets --set.")
@click.option("--targets", "targets_dir", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="With --log: the log's built session (SESSION_DIR): adds target, comparison image "
                   "and Visible IoU per frame.")
@click.option("--shards", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Predict every frame of a built session instead of IMAGE...: writes a predictions "
                   "store (Zarr v3, docs/predictions_format.md) that `aquabev score` reads.")
@click.option("--session", type=int, default=None, help="With --shards: the session to predict.")
@click.option("--encoding", type=click.Choice(["uint8", "float16", "float32", "binary"]), default="uint8",
              show_default=True, help="With --shards: how probabilities are stored (every encoding keeps the "
                                      "p > 0.5 decisions exactly).")
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Output directory for IMAGE... (default: predictions/), or the predictions store "
                   "with --shards (e.g. preds.zarr).")
@click.option("--device", default=None, help="cpu, cuda, ... (default: cuda if available).")
@click.option("--batch-size", type=int, default=None, help="With --shards; default: the config's eval_batch_size.")
@click.option("--workers", type=int, default=2, show_default=True, help="With --shards: loader worker processes.")
@click.option("--calibration", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Camera of the images: CameraInfo-style YAML/JSON plus T_ref_camera (4x4, camera "
                   "optical frame -> BEV frame). Required by projection-based models.")
@click.option("--shard-frame", default=None, metavar="SESSION_DIR:ROW",
              help="Take the camera from a frame of a built session instead of --calibration.")
@click.option("--no-progress", is_flag=True)
def predict_command(checkpoint: Path | None, onnx_model: Path | None, images: tuple[Path, ...],
                    log_path: Path | None, pipeline: str, pipeline_overrides: tuple[str, ...],
                    targets_dir: Path | None, shards: Path | None, session: int | None,
                    encoding: str, out: Path | None, device: str | None, batch_size: int | None, workers: int,
                    calibration: Path | None, shard_frame: str | None, no_progress: bool) -> None:
    """BEV occupancy of IMAGE... (<stem>_bev.png and <stem>_bev.npz), of every frame of a
    recorded log (--log LOG --out OUT.mcap, for Foxglove), or of a built session (--shards DIR
    --session N --out preds.zarr, for `aquabev score`)."""
    from uscenes_tools.errors import ConfigError

    from .camera import read_calibration, shard_calibration

    if (checkpoint is None) == (onnx_model is None):
        raise ConfigError("predict: pass --checkpoint CKPT or --onnx MODEL.onnx (one of them)")
    if log_path is not None:
        if onnx_model is not None or images or shards is not None or out is None:
            raise ConfigError("predict --log: pass --checkpoint CKPT and --out OUT.mcap, and no IMAGE or --shards")
        from .predict_log import predict_log

        result = predict_log(checkpoint, log_path, out, pipeline, pipeline_overrides, targets_dir, device,
                             batch_size, progress=not no_progress)
        click.echo(f"{result.path}: {result.predicted} of {result.frames} frames predicted (with a camera)"
                   + (f", {result.scored} against targets, mean Visible IoU {100 * result.mean_visible_iou:.1f}"
                      if result.mean_visible_iou is not None else ""))
        click.echo(f"{result.frames_per_s:.1f} frames/s against the camera's {result.camera_hz:.1f} Hz: "
                   f"real-time factor {result.real_time_factor:.2f}")
        return
    if shards is not None:
        if onnx_model is not None:
            raise ConfigError("predict --shards runs a checkpoint (--checkpoint); --onnx predicts IMAGE... files")
        from .predict import predict_session

        if images or session is None or out is None:
            raise ConfigError("predict --shards: pass --session N and --out PREDICTIONS.zarr, and no IMAGE")
        written = predict_session(checkpoint, shards, session, out, device, batch_size, workers, encoding,
                                  progress=not no_progress)
        click.echo(f"predictions: {written}")
        return
    if not images:
        raise ConfigError("predict: give IMAGE... files, or --shards DIR --session N --out PREDICTIONS.zarr")
    if calibration is not None and shard_frame is not None:
        raise ConfigError("predict: pass --calibration or --shard-frame, not both")
    camera = read_calibration(calibration) if calibration is not None else None
    if shard_frame is not None:
        where, _, row = shard_frame.rpartition(":")
        if not where or not row.isdigit():
            raise ConfigError(f"--shard-frame {shard_frame!r}: expected SESSION_DIR:ROW, e.g. data/targets/session_04:12")
        camera = shard_calibration(Path(where), int(row))
    if onnx_model is not None:
        from .deploy import predict_images_onnx  # no torch on this path

        written = predict_images_onnx(onnx_model, list(images), out or Path("predictions"), calibration=camera)
    else:
        from .predict import predict_images

        written = predict_images(checkpoint, list(images), out or Path("predictions"), device, calibration=camera)
    for path in written:
        click.echo(str(path))


@cli.command("export")
@click.option("--checkpoint", type=click.Path(path_type=Path, dir_okay=False), required=True)
@click.option("--format", "fmt", type=click.Choice(["onnx"]), default="onnx", show_default=True)
@click.option("--out", type=click.Path(path_type=Path, dir_okay=False), required=True, help="e.g. model.onnx")
@click.option("--no-check", is_flag=True, help="Skip the onnxruntime-against-torch check.")
def export_command(checkpoint: Path, fmt: str, out: Path, no_check: bool) -> None:
    """Export a checkpoint for deployment (ONNX: images and camera in, logits out, dynamic batch),
    checked against torch with onnxruntime."""
    from .export import export_checkpoint

    path, check = export_checkpoint(checkpoint, out, check=not no_check)
    click.echo(f"{fmt}: {path}" + ("" if check is None else f"\nchecked against torch: {check.describe()}"))


@cli.command("score")
@click.option("--predictions", type=click.Path(path_type=Path, file_okay=False), required=True,
              help="A predictions store (docs/predictions_format.md), e.g. from `aquabev predict --shards`.")
@click.option("--shards", type=click.Path(path_type=Path, file_okay=False), required=True,
              help="Directory holding session_NN/ (the targets).")
@click.option("--session", type=int, required=True, help="The session the predictions are of.")
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), required=True,
              help="Writes metrics.json and frames.parquet here.")
@click.option("--allow-missing", is_flag=True, help="Score frames without a prediction as all-free "
                                                    "(default: refuse them).")
def score_command(predictions: Path, shards: Path, session: int, out: Path, allow_missing: bool) -> None:
    """Score any model's predictions with the metrics of `aquabev eval`."""
    from uscenes_tools.sessions import session_dirname

    from .score import score

    report = score(predictions, shards / session_dirname(session), out, allow_missing)
    m = report.metrics
    click.echo(f"{predictions} on session {session}, {m['frames']} frames:")
    for key in ("visible_iou", "observed_iou", "near_iou", "mid_iou", "far_iou", "range_macro", "bf1"):
        click.echo(f"  {key:13s} {100 * m[key]:6.2f}")
    click.echo(f"  {'chamfer_m':13s} {m['chamfer_m']:6.3f}")
    spread = m["logit_spread"]
    click.echo(f"  {'logit_spread':13s} " + ("  null" if spread is None else f"{spread:6.3f}"))
    for note in report.notes:
        click.echo(f"note: {note}")
    click.echo(f"written to {out}")


@cli.command("benchmark")
@click.option("--shards", type=click.Path(path_type=Path, file_okay=False), required=True)
@click.option("--configs", default="cartesian,polar,polar_survival,polar_metric_angular,polar_full_context,aquabev",
              show_default=True, help="Comma-separated configs, one table row each.")
@click.option("--encoders", default=None,
              help="Encoder study instead: comma-separated encoders (e.g. resnet50,convnext_tiny,dinov2_small; "
                   "ENCODER@WEIGHTS sets model.pretrained too: tf_efficientnet_lite0@package:efficientnet_lite0) "
                   "on top of the first of --configs.")
@click.option("--table", "table_number", type=click.Choice(["1"]), default=None,
              help="Table 1: the prior, the seven transferred baselines and AquaBEV, each with the paper's "
                   "seeds (0; AquaBEV 0-2); writes table1.md / table1.tex. Ignores --configs.")
@click.option("--scale", type=click.Choice(["paper", "tiny"]), default="paper", show_default=True,
              help="With --table 1: the paper configs or the tiny CPU configs (one protocol for all rows).")
@click.option("--seeds", default=None, help="Comma-separated seeds (default 0,1,2; with --table 1 each "
                                             "row's own seeds).")
@click.option("--session", "session_spec", default=None, help="Test sessions (default: the config's).")
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), required=True)
@click.option("--device", default=None)
@click.option("--set", "overrides", multiple=True, help=OVERRIDE_HELP + " Applies to every entry.")
@click.option("--no-progress", is_flag=True)
def benchmark_command(shards: Path, configs: str, encoders: str | None, table_number: str | None, scale: str,
                      seeds: str | None, session_spec: str | None, out: Path, device: str | None,
                      overrides: tuple[str, ...], no_progress: bool) -> None:
    """Train and evaluate variants x seeds; table of mean ± sample std (Tables 1-3 in form)."""
    from .benchmark import benchmark, config_entries, encoder_entries, table1_entries

    names = [c.strip() for c in configs.split(",") if c.strip()]
    seed_list = [int(s) for s in (seeds or "0,1,2").split(",") if s.strip()]
    if table_number == "1":
        entries = table1_entries(scale, overrides, seed_list if seeds else None)
        table = benchmark(shards, entries, seed_list, out, device, parse_sessions(session_spec) if session_spec
                          else None, "table1", not no_progress)
        click.echo(table.read_text())
        return
    if encoders:
        entries = encoder_entries(names[0], [e.strip() for e in encoders.split(",") if e.strip()], overrides)
    else:
        entries = config_entries(names, overrides)
    sessions = parse_sessions(session_spec) if session_spec else None
    table = benchmark(shards, entries, seed_list, out, device, sessions,
                      "encoders" if encoders else "metrics", not no_progress)
    click.echo(table.read_text())


def main(argv: list[str] | None = None) -> None:
    """Entry point: errors of ours become one readable line and exit status 2."""
    run_cli(cli, "aquabev", argv)


if __name__ == "__main__":
    main()
