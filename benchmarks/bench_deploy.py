"""Deployment on CPU: torch against onnxruntime, on the demo's frames.

For each model (a checkpoint, and the tiny baselines at random weights, which is enough for
speed): export to ONNX, check onnxruntime against torch on real frames of a built session
(largest logit difference, share of valid cells with the same decision), and time

- batch-1 inference (ms per frame, median of ``--repeats``) in torch and in onnxruntime;
- end to end (frames/s): JPEG decode and preparation (``aquabev.camera.decode_resized``) plus
  batch-1 inference, over ``--frames`` frames of the session, in torch and in onnxruntime.

``--log`` also times ``aquabev predict --log`` (read, align, decode, predict, write the MCAP)
with the checkpoint, as frames/s and the real-time factor against the log's camera rate.

    .venv/bin/python benchmarks/bench_deploy.py --shards /tmp/demo/targets --session 4 \
        --checkpoint runs/tiny_pretrained/best.pt --baselines all --log /tmp/demo/raw/session_04/scene_000.mcap
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from aquabev.camera import Lens, Undistorter, decode_resized
from aquabev.checkpoint import load_model, save_checkpoint
from aquabev.config import load_config
from aquabev.deploy import OnnxPredictor
from aquabev.export import GraphInputs, export_model
from aquabev.model.baselines import TRANSFERRED
from aquabev.model.registry import build_model
from uscenes_tools.store import TargetsReader


def session_frames(session_dir: Path, count: int) -> list[dict]:
    """``count`` frames spread over the session: bytes, lens and pose as stored."""
    reader = TargetsReader(session_dir)
    rows = np.linspace(0, len(reader) - 1, min(count, len(reader))).astype(int)
    frames = []
    for row in rows:
        camera = reader.camera(int(row))
        data, encoding = reader.rgb(int(row))
        frames.append({"data": data, "encoding": encoding, "camera": camera})
    return frames


def prepare(frame: dict, image_size: tuple[int, int], undistorter: Undistorter) -> tuple[np.ndarray, ...]:
    """One frame -> (images (1, 3, H, W) float32, K (1, 3, 3), T (1, 4, 4)) as the loader does."""
    from aquabev.camera import rescale_intrinsics

    camera = frame["camera"]
    rgb = decode_resized(frame["data"], frame["encoding"], camera.width, camera.height, image_size,
                         Lens(camera.K, camera.D, camera.distortion_model), undistorter)
    images = np.ascontiguousarray(rgb.transpose(2, 0, 1))[None].astype(np.float32)
    K = rescale_intrinsics(camera.K, (camera.width, camera.height), (image_size[1], image_size[0]))
    return images, K[None].astype(np.float32), camera.T_ref_camera[None].astype(np.float32)


def median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def bench_model(label: str, model, cfg, frames: list[dict], repeats: int, workdir: Path) -> str:
    model = model.eval()
    uses_geometry = model.uses_geometry
    size = cfg.data.image_size
    undistorter = Undistorter()
    prepared = [prepare(f, size, undistorter) for f in frames]
    pick = (lambda p: p) if uses_geometry else (lambda p: p[:1])
    graph = GraphInputs(model)
    path = export_model(model, cfg, workdir / f"{label}.onnx")
    predictor = OnnxPredictor(path)
    # Agreement on real frames.
    diffs, agree = [], []
    valid = model.valid.cpu().numpy().astype(bool)
    for p in prepared:
        with torch.inference_mode():
            expected = graph(*(torch.from_numpy(x) for x in pick(p))).numpy()
        got = predictor.logits(*pick(p))
        diffs.append(float(np.abs(got - expected).max()))
        agree.append(float(((got > 0) == (expected > 0))[:, valid].mean()))
    first = pick(prepared[0])
    first_torch = tuple(torch.from_numpy(x) for x in first)

    def torch_once() -> None:
        with torch.inference_mode():
            graph(*first_torch)

    torch_ms = median_ms(torch_once, repeats)
    onnx_ms = median_ms(lambda: predictor.logits(*first), repeats)

    def end_to_end(run_onnx: bool) -> float:
        fresh = Undistorter()
        start = time.perf_counter()
        for f in frames:
            p = pick(prepare(f, size, fresh))
            if run_onnx:
                predictor.logits(*p)
            else:
                with torch.inference_mode():
                    graph(*(torch.from_numpy(x) for x in p))
        return len(frames) / (time.perf_counter() - start)

    return (f"| {label} | {cfg.name} | {torch_ms:.1f} | {onnx_ms:.1f} | {end_to_end(False):.1f} | "
            f"{end_to_end(True):.1f} | {max(diffs):.1e} | {100 * min(agree):.3f} |")


def bench_log(label: str, checkpoint: Path, log_path: Path, workdir: Path) -> str:
    """``predict --log`` on ``log_path``: the prediction loop's frames/s (decode, predict, write
    the MCAP), and the whole command's wall time (reading and aligning the log included)."""
    from aquabev.predict_log import predict_log

    start = time.perf_counter()
    result = predict_log(checkpoint, log_path, workdir / "log.mcap", progress=False)
    total = time.perf_counter() - start
    return (f"| {label} | {result.predicted} | {result.frames_per_s:.1f} | {result.real_time_factor:.2f} | "
            f"{total:.1f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shards", type=Path, required=True)
    parser.add_argument("--session", type=int, default=4)
    parser.add_argument("--checkpoint", type=Path, default=None, help="e.g. runs/tiny_pretrained/best.pt")
    parser.add_argument("--baselines", default="all", help="comma-separated, 'all' or 'none'")
    parser.add_argument("--frames", type=int, default=48)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--log", type=Path, default=None, help="a raw log of the session, for predict --log")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_flush_denormal(True)
    session_dir = args.shards / f"session_{args.session:02d}"
    frames = session_frames(session_dir, args.frames)
    grid, polar = TargetsReader(session_dir).grid, TargetsReader(session_dir).polar
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {len(frames)} frames of {session_dir}")
    print("| model | config | torch ms (batch 1) | onnxruntime ms | torch frames/s end to end | "
          "onnxruntime frames/s end to end | max logit diff | decisions agree (%, worst frame) |")
    print("|---|---|---|---|---|---|---|---|")
    names = [] if args.baselines == "none" else list(TRANSFERRED) if args.baselines == "all" else args.baselines.split(",")
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        checkpoints: list[tuple[str, Path]] = []
        if args.checkpoint is not None:
            model, cfg, _ = load_model(args.checkpoint)
            print(bench_model("AquaBEV (checkpoint)", model, cfg, frames, args.repeats, workdir), flush=True)
            checkpoints.append(("AquaBEV (checkpoint)", args.checkpoint))
        for name in names:
            torch.manual_seed(0)
            cfg = load_config(f"tiny_{name}", ['model.pretrained="none"'])
            model = build_model(cfg.model, grid, polar, cfg.data.image_size)
            print(bench_model(name, model, cfg, frames, args.repeats, workdir), flush=True)
            save_checkpoint(workdir / f"{name}.pt", model, cfg, epoch=0)
            checkpoints.append((name, workdir / f"{name}.pt"))
        if args.log is not None:
            print(f"\n`predict --log {args.log}` (torch):\n")
            print("| model | frames predicted | frames/s (decode, predict, write) | real-time factor | "
                  "command wall s (reading the log included) |")
            print("|---|---|---|---|---|")
            for label, path in checkpoints:
                print(bench_log(label, path, args.log, workdir), flush=True)


if __name__ == "__main__":
    main()
