"""End-to-end ``build-targets`` speed, peak memory, and targets-store read speed.

Builds one session of raw logs (by default a synthetic one, simulated first with
``uscenes-tools synth`` into a temporary directory) and reports frames/s, wall time, CPU time per
frame of the whole process tree (robust to other load: two idle cores give about
2000 / (ms per frame) frames/s), the peak resident memory of the main process and of the
workers, and the machine's load (the machine is shared: compare figures at similar load). ``--memory-scaling`` also builds the first half of
the session's scenes alone, to compare peak memory (it must not grow with session length). ``--read`` measures ``TargetsReader`` on the built session: whole-shard
``read_block``, sequential and random single-frame reads.

``--marginal`` measures what a build costs in one process (``--workers 1``, so that every CPU
second is counted): ``--repeat`` builds, each in a fresh process, of a session of
``--steady-scenes`` scenes (those of ``--session`` and the next sessions, linked into one), and
prints the steady-state CPU per frame (the CPU between the end of the first scene and the end of
the last, over their frames) and the start-up (the CPU that does not scale with frames: imports,
definition, kernels, the session's index and manifest). ``--stages`` adds the CPU of each stage
of one more such build, the stages' functions wrapped with CPU timers.

    .venv/bin/python benchmarks/bench_build.py [--raw-root DIR] [--session 4] [--workers 2]
        [--scenes 4] [--seconds 30] [--memory-scaling] [--read] [--marginal [--repeat 3] [--steady-scenes 6] [--stages]]
"""

from __future__ import annotations

import argparse
import itertools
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


# The stages of a one-process build, as (label, module, function) to wrap with a CPU timer. A
# stage's figure is the CPU its calls take (nested stages are not subtracted: none of these
# calls another).
STAGES = (
    ("read + decode the log", "uscenes_tools.build.workers", "_read"),
    ("hash the log (sha256)", "uscenes_tools.build.workers", "sha256_of"),
    ("align", "uscenes_tools.build.scene", "align_scene"),
    ("accumulate", "uscenes_tools.frame_recipe", "accumulate"),
    ("ray cast", "uscenes_tools.frame_recipe", "raycast_bev_indexed"),
    ("diagnose", "uscenes_tools.build.scene", "diagnose_scene"),
    ("write the scene part", "uscenes_tools.build.workers", "write_part"),
    ("read the part back", "uscenes_tools.build.session", "_part_block"),
    ("write the index", "uscenes_tools.build.session", "write_index"),
    ("manifest (hash the store)", "uscenes_tools.build.session", "make_manifest"),
)
# One build in one process (``--workers 1``: every CPU second is this process's). Prints the CPU
# spent before the build starts (imports, definition), after each scene (``progress``), at
# the end, and, with stages given, each stage's CPU.
RUNNER = """
import importlib, json, sys, time
from pathlib import Path
from uscenes_tools.build import build_session
from uscenes_tools.config import load_pipeline
stages = json.loads(sys.argv[4])
spent = {label: 0.0 for label, _, _ in stages}
def timed(label, fn):
    def wrapper(*args, **kwargs):
        start = time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            spent[label] += time.process_time() - start
    return wrapper
for label, module, name in stages:
    m = importlib.import_module(module)
    setattr(m, name, timed(label, getattr(m, name)))
if stages:  # the zarr writes: a method of the store's writer
    from uscenes_tools.store import writer
    writer.TargetsWriter.append = timed("write the store (zarr)", writer.TargetsWriter.append)
    spent["write the store (zarr)"] = 0.0
cfg = load_pipeline()
marks = []
ready = time.process_time()
s = build_session(int(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]), cfg, 1,
                  progress=lambda scene, frames: marks.append((time.process_time(), frames)))
print(json.dumps({"frames": s.frames_total, "ready": ready, "marks": marks, "end": time.process_time(),
                  "stages": spent}))
"""


def steady_raw_root(raw: Path, session: int, tmp: Path, scenes: int) -> tuple[Path, int]:
    """A raw root whose session ``session`` holds ``scenes`` scenes: those of ``raw``'s sessions
    from ``session`` on, as symlinks, so that a build has several steady-state scenes."""
    root = tmp / "steady_raw"
    directory = root / session_dirname(session)
    if directory.is_dir():  # made by an earlier call
        return root, len(discover_scenes(root, session))
    directory.mkdir(parents=True)
    sources = [s for n in range(session, session + 20) if (raw / session_dirname(n)).is_dir()
               for s in discover_scenes(raw, n)]
    for k, scene in enumerate(sources[:scenes]):
        (directory / f"scene_{k:03d}{scene.path.suffix}").symlink_to(scene.path.resolve())
    return root, min(scenes, len(sources))


def run_one_process(raw: Path, session: int, out: Path, stages: tuple = ()) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    result = subprocess.run([sys.executable, "-c", RUNNER, str(session), str(raw), str(out), json.dumps(stages)],
                            check=True, capture_output=True, text=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


def steady_state(r: dict) -> tuple[float, float]:
    """(ms of CPU per frame after the first scene, s of CPU that do not scale with frames)."""
    marks = r["marks"]
    cpu = sum(b[0] - a[0] for a, b in itertools.pairwise(marks))
    frames = sum(frames for _, frames in marks[1:])
    steady_ms = cpu / frames * 1e3
    return steady_ms, r["end"] - r["frames"] * steady_ms / 1e3


def run_marginal(raw: Path, session: int, tmp: Path, repeat: int, scenes: int) -> tuple[float, float, list[str]]:
    """(steady-state ms per frame, start-up s, lines): ``repeat`` one-process builds of a session
    of ``scenes`` scenes; medians over the builds."""
    root, scenes = steady_raw_root(raw, session, tmp, scenes)
    runs = [run_one_process(root, session, tmp / f"out_marginal_{k}") for k in range(repeat)]
    steady = [steady_state(r) for r in runs]
    steady_ms = float(np.median([ms for ms, _ in steady]))
    startup = float(np.median([s for _, s in steady]))
    ready = float(np.median([r["ready"] for r in runs]))
    lines = [f"{repeat} builds of {scenes} scenes, {runs[0]['frames']} frames, one process each:",
             f"steady state: {steady_ms:.2f} ms CPU per frame (runs {', '.join(f'{m:.2f}' for m, _ in steady)})",
             f"start-up: {startup:.2f} s CPU that does not scale with frames (runs "
             f"{', '.join(f'{s:.2f}' for _, s in steady)}), of which {ready:.2f} s before the build starts "
             f"(imports, definition)  [{load()}]"]
    return steady_ms, startup, lines


def run_stages(raw: Path, session: int, tmp: Path, scenes: int) -> list[str]:
    """The CPU of each stage of one build in one process, as table lines."""
    root, _ = steady_raw_root(raw, session, tmp, scenes)
    r = run_one_process(root, session, tmp / "out_stages", STAGES)
    frames, build = r["frames"], r["end"] - r["ready"]
    lines = ["| stage | CPU ms per frame |", "|---|---|"]
    for label, seconds in r["stages"].items():
        lines.append(f"| {label} | {seconds / frames * 1e3:.2f} |")
    lines.append(f"| the rest (rows, masks, collect, summary) | {(build - sum(r['stages'].values())) / frames * 1e3:.2f} |")
    lines.append(f"| **build, all stages** | **{build / frames * 1e3:.2f}** |")
    lines.append(f"| before the build (imports, definition) | {r['ready']:.2f} s |")
    return lines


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
    parser.add_argument("--marginal", action="store_true", help="steady-state CPU per frame and start-up CPU")
    parser.add_argument("--repeat", type=int, default=3, help="builds of each kind for --marginal")
    parser.add_argument("--stages", action="store_true", help="with --marginal: CPU per stage")
    parser.add_argument("--steady-scenes", type=int, default=6,
                        help="scenes of the --marginal builds (the given session's and the next ones')")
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
        if args.marginal:
            _, _, lines = run_marginal(raw, args.session, tmp_path, args.repeat, args.steady_scenes)
            print("\n".join(lines))
            if args.stages:
                print("\n".join(run_stages(raw, args.session, tmp_path, args.steady_scenes)))
            return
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
