"""End-to-end ``build-targets`` speed, peak memory, and targets-store read speed.

Builds one session of raw logs (by default a synthetic one, simulated first with
``uscenes-tools synth`` into a temporary directory) and reports frames/s, wall time, CPU time per
frame of the whole process tree (robust to other load: two idle cores give about
2000 / (ms per frame) frames/s), the peak resident memory of the main process and of the
workers, and the machine's load (the machine is shared: compare figures at similar load). ``--memory-scaling`` also builds the first half of
the session's scenes alone, to compare peak memory (it must not grow with session length). ``--read`` measures ``TargetsReader`` on the built session: whole-shard
``read_block``, sequential and random single-frame reads.

    .venv/bin/python benchmarks/bench_build.py [--raw-root DIR] [--session 4] [--workers 2]
        [--scenes 4] [--seconds 30] [--memory-scaling] [--read]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from uscenes_tools.build import discover_scenes
from uscenes_tools.config import load_pipeline
from uscenes_tools.sessions import session_dirname
from uscenes_tools.store import TargetsReader


def load() -> str:
    return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def synthesize(root: Path, session: int, scenes: int, seconds: float) -> Path:
    """Simulated raw logs of one session under ``root`` (the simulator's own CLI)."""
    command = [sys.executable, "-m", "uscenes_tools.cli", "synth", "--out", str(root),
               "--sessions", str(session), "--scenes-per-session", str(scenes), "--seconds",
               str(seconds), "--workers", "2", "--no-progress"]
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
    return root


def half_session(raw_root: Path, session: int, root: Path) -> Path:
    """A raw root whose session holds the first half of ``raw_root``'s scenes (symlinks)."""
    scenes = discover_scenes(raw_root, session)
    directory = root / session_dirname(session)
    directory.mkdir(parents=True)
    for scene in scenes[: max(1, len(scenes) // 2)]:
        (directory / scene.path.name).symlink_to(scene.path.resolve())
    return root


def run_build(raw_root: Path, session: int, workers: int, out_root: Path) -> dict[str, float]:
    """One cold build (fresh output directory) in a fresh process, so peak memory is its own."""
    code = (
        "import json, resource, sys, time; from pathlib import Path\n"
        "from uscenes_tools.build import build_session\n"
        "from uscenes_tools.config import load_pipeline\n"
        "t = time.perf_counter()\n"
        f"s = build_session({session}, Path({str(raw_root)!r}), Path({str(out_root)!r}), load_pipeline(), {workers})\n"
        "dt = time.perf_counter() - t\n"
        "me, kids = (resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))\n"
        "cpu = me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime\n"
        "print(json.dumps({'frames': s.frames_total, 'written': s.frames_written, 'seconds': dt,"
        " 'cpu_seconds': cpu, 'main_mib': me.ru_maxrss / 1024, 'worker_mib': kids.ru_maxrss / 1024}))\n"
    )
    shutil.rmtree(out_root, ignore_errors=True)
    result = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


def report_build(label: str, r: dict[str, float]) -> None:
    cpu_ms = r["cpu_seconds"] / r["frames"] * 1e3  # whole process tree, imports included
    print(f"{label}: {r['frames']:.0f} frames ({r['written']:.0f} written) in {r['seconds']:.2f} s = "
          f"{r['frames'] / r['seconds']:.0f} frames/s; CPU {cpu_ms:.1f} ms/frame (all processes); "
          f"peak RSS main {r['main_mib']:.0f} MiB, largest worker {r['worker_mib']:.0f} MiB  [{load()}]")


def bench_read(session_dir: Path) -> None:
    reader = TargetsReader(session_dir)
    n = len(reader)
    t = time.perf_counter()
    for start, stop in reader.shard_ranges():
        block = reader.read_block(start, stop)
        _ = [block.rgb(k) for k in range(len(block))]
    dt = time.perf_counter() - t
    print(f"read_block over whole shards: {n / dt:.0f} frames/s (grid + masks + image bytes)")
    fresh = TargetsReader(session_dir)
    t = time.perf_counter()
    for i in range(n):
        fresh.targets(i)
        fresh.rgb(i)
    print(f"sequential targets(i) + rgb(i) (shard cache): {n / (time.perf_counter() - t):.0f} frames/s")
    order = np.random.default_rng(0).permutation(n)[: min(n, 200)]
    fresh = TargetsReader(session_dir, cache_shards=0)
    t = time.perf_counter()
    for i in order:
        fresh.targets(int(i))
        fresh.rgb(int(i))
    print(f"random targets(i) + rgb(i): {len(order) / (time.perf_counter() - t):.0f} frames/s  [{load()}]")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--raw-root", type=Path, help="existing raw root (default: synthesize one)")
    parser.add_argument("--session", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--scenes", type=int, default=4, help="scenes to synthesize")
    parser.add_argument("--seconds", type=float, default=30.0, help="seconds per synthesized scene")
    parser.add_argument("--memory-scaling", action="store_true")
    parser.add_argument("--read", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_build_") as tmp:
        tmp_path = Path(tmp)
        t = time.perf_counter()
        raw = args.raw_root or synthesize(tmp_path / "raw", args.session, args.scenes, args.seconds)
        if args.raw_root is None:
            print(f"synthesized {args.scenes} x {args.seconds:g} s in {time.perf_counter() - t:.0f} s")
        scenes = discover_scenes(raw, args.session)
        print(f"{len(scenes)} scenes in {raw / session_dirname(args.session)}; workers {args.workers}; "
              f"pipeline {load_pipeline().name}; {os.cpu_count()} CPUs")
        out = tmp_path / "out"
        report_build("build-targets", run_build(raw, args.session, args.workers, out))
        if args.memory_scaling:
            half = half_session(raw, args.session, tmp_path / "half")
            report_build(f"first half of the scenes ({len(discover_scenes(half, args.session))})",
                         run_build(half, args.session, args.workers, tmp_path / "out_half"))
        if args.read:
            bench_read(out / session_dirname(args.session))


if __name__ == "__main__":
    main()
