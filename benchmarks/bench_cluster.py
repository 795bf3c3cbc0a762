"""build-targets on the process pool against Dask (issue 27): frames/s of whole builds, Dask's
overhead per scene, the client's serial merge, and a projection to USCenes and to 1,000 hours
of logs at N worker cores.

Each build runs in a fresh process (``build_session`` per session for the pool, the Dask
executor's ``build_sessions`` on a ``LocalCluster`` for Dask: what the CLI calls), into a fresh
output directory; wall time and the CPU seconds of the whole process tree (workers included)
are reported. A first, unmeasured Dask build of one session fills the workers' numba cache
(each node has its own: ``NUMBA_CACHE_DIR``). Then the outputs are compared with
``compare_stores`` (attributes except provenance.command).

    python benchmarks/bench_cluster.py --raw-root /tmp/demo/raw [--sessions all] [--out DIR]
        [--configs pool:1,pool:2,dask:1,dask:2] [--round-trips 200]
    python benchmarks/bench_cluster.py --scene-memory RAW_ROOT [--scene-memory RAW_ROOT2]

``--scene-memory`` measures how one scene task's peak memory grows with the scene's length
(the first scene of each session of RAW_ROOT, in a fresh process).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from compare_stores import compare_session

from uscenes_tools.sessions import parse_sessions, session_dirname

POOL = """
import json, sys, time; from pathlib import Path
from uscenes_tools.build import build_session
from uscenes_tools.config import load_pipeline
raw, out, workers, sessions = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), json.loads(sys.argv[4])
t = time.perf_counter()
summaries = [build_session(s, raw, out, load_pipeline(), workers) for s in sessions]
print(json.dumps({"seconds": time.perf_counter() - t, "frames": sum(s.frames_total for s in summaries),
                  "scenes": sum(s.scenes for s in summaries)}))
"""

DASK = """
import json, sys, time; from pathlib import Path
from uscenes_tools.build.cluster import DaskStats, build_sessions, connect
from uscenes_tools.config import load_pipeline
raw, out, workers, sessions = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), json.loads(sys.argv[4])
t0 = time.perf_counter()
with connect(f"local:{workers}") as connection:
    t = time.perf_counter()
    stats = DaskStats()
    results = list(build_sessions(connection.client, sessions, raw, out, load_pipeline(), stats=stats))
    seconds = time.perf_counter() - t
assert all(r.error is None for r in results), [str(r.error) for r in results]
print(json.dumps({"seconds": seconds, "with_startup": time.perf_counter() - t0,
                  "frames": sum(r.summary.frames_total for r in results),
                  "scenes": sum(r.summary.scenes for r in results), "submitted": stats.submitted,
                  "workers_used": len(stats.workers), "task_seconds": stats.task_seconds,
                  "task_cpu_seconds": stats.task_cpu_seconds, "merge_seconds": stats.merge_seconds,
                  "merge_cpu_seconds": stats.merge_cpu_seconds}))
"""


SCENE_MEMORY = """
import json, sys, tempfile, time; from pathlib import Path
from uscenes_tools.build import discover_scenes
from uscenes_tools.build.workers import SceneJob, build_scene
from uscenes_tools.config import load_pipeline
def peak_mib():
    return int(next(l for l in open("/proc/self/status") if l.startswith("VmHWM")).split()[1]) / 1024
raw, session = Path(sys.argv[1]), int(sys.argv[2])
scene = discover_scenes(raw, session)[0]
cfg = load_pipeline()
before = peak_mib()
with tempfile.TemporaryDirectory() as parts:
    t = time.process_time()
    outcome = build_scene(SceneJob(session, scene, cfg, Path(parts)))
    part_mib = sum(f.stat().st_size for f in Path(parts).iterdir()) / 2**20
    print(json.dumps({"frames": len(outcome.meta.rows), "log_mib": scene.path.stat().st_size / 2**20,
                      "part_mib": part_mib,
                      "peak_mib": peak_mib(), "before_mib": before, "cpu_s": time.process_time() - t}))
"""


def scene_memory(raw: Path, session: int) -> dict:
    """Peak memory of one scene task (a fresh process building the session's first scene)."""
    result = subprocess.run([sys.executable, "-c", SCENE_MEMORY, str(raw), str(session)], check=True,
                            capture_output=True, text=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


def load() -> str:
    return ", ".join(f"{x:.2f}" for x in os.getloadavg())


def run(kind: str, workers: int, raw: Path, out: Path, sessions: list[int]) -> dict:
    """One cold build in a fresh process; CPU seconds of that process and all its children."""
    shutil.rmtree(out, ignore_errors=True)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start_load = load()
    result = subprocess.run([sys.executable, "-c", POOL if kind == "pool" else DASK, str(raw), str(out),
                             str(workers), json.dumps(sessions)], check=True, capture_output=True, text=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    record = json.loads(result.stdout.strip().splitlines()[-1])
    record["cpu_seconds"] = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    record["load"] = f"{start_load} -> {load()}"
    return record


def overhead(round_trips: int, raw: Path, session: int) -> dict:
    """Dask's cost per scene task on a LocalCluster of one worker: the round trip of a task
    that does nothing, and of one that returns a real scene's TaskResult (its transfer)."""
    import dask
    from distributed import Client, LocalCluster

    from uscenes_tools import __version__
    from uscenes_tools.build import discover_scenes
    from uscenes_tools.build.cluster import SCHEDULER_CONFIG, run_scene
    from uscenes_tools.build.workers import SceneJob
    from uscenes_tools.config import load_pipeline

    with tempfile.TemporaryDirectory() as parts:  # one real scene's result, built here
        scene = discover_scenes(raw, session)[0]
        result = run_scene(SceneJob(session, scene, load_pipeline(), Path(parts)), __version__)
    payload = pickle.dumps(result)
    with (dask.config.set(SCHEDULER_CONFIG),
          LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster,
          Client(cluster) as client):
        client.submit(pickle.loads, payload, pure=False).result()  # warm: the worker imports the toolkit
        figures = {}
        for label, fn, arg in (("noop", _noop, b""), ("scene_result", pickle.loads, payload)):
            start = time.perf_counter()
            for _ in range(round_trips):
                client.submit(fn, arg, pure=False).result()
            figures[f"{label}_ms"] = (time.perf_counter() - start) / round_trips * 1e3
    figures["result_bytes"] = len(payload)
    figures["result_frames"] = len(result.outcome.meta.rows)
    return figures


def _noop(_: bytes) -> None:
    return None


# ---------------------------------------------------------------------------------------------
# Projection


def projection(c_s: float, overhead_s: float, merge_s: float, frames: float, scenes: int,
               cores: int) -> dict:
    """Wall time of a build of ``scenes`` equal scenes (``frames`` in all) on ``cores`` worker
    cores, each scene one task: ceil(scenes / cores) waves of one scene task each (the compute),
    against one client merging every frame in turn (the merge, which overlaps the compute)."""
    per_scene = frames / scenes * c_s + overhead_s
    compute = math.ceil(scenes / cores) * per_scene
    merge = frames * merge_s
    return {"compute_s": compute, "ideal_s": frames * c_s / cores, "merge_s": merge,
            "wall_s": max(compute, merge)}


def _hms(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--raw-root", type=Path, help="the sessions to build (not with --scene-memory)")
    parser.add_argument("--sessions", default="all")
    parser.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "bench_cluster")
    parser.add_argument("--configs", default="pool:1,pool:2,dask:1,dask:2")
    parser.add_argument("--round-trips", type=int, default=200)
    parser.add_argument("--scene-memory", type=Path, action="append", metavar="RAW_ROOT",
                        help="only: the peak memory of one scene task, for each session of RAW_ROOT (repeatable)")
    args = parser.parse_args()
    if args.scene_memory:
        for raw in args.scene_memory:
            for directory in sorted(raw.glob("session_*")):
                m = scene_memory(raw, int(directory.name.split("_")[1]))
                grown = m["peak_mib"] - m["before_mib"]
                print(f"{raw}/{directory.name}: first scene {m['frames']} frames, log {m['log_mib']:.0f} MiB: peak "
                      f"{m['peak_mib']:.0f} MiB ({m['before_mib']:.0f} MiB after imports, +{grown:.0f} MiB = "
                      f"{grown / m['frames'] * 1024:.0f} KiB a frame); part {m['part_mib']:.0f} MiB; {m['cpu_s']:.1f} CPU s",
                      flush=True)
        return
    if args.raw_root is None:
        parser.error("--raw-root is required")
    sessions = parse_sessions(args.sessions)
    if args.sessions == "all":
        sessions = [s for s in sessions if (args.raw_root / session_dirname(s)).is_dir()]
    print(f"sessions {sessions}; load average {load()}", flush=True)
    run("dask", 1, args.raw_root, args.out / "warm", sessions[:1])  # fills this node's numba cache
    records = {}
    for config in args.configs.split(","):
        kind, workers = config.split(":")
        r = run(kind, int(workers), args.raw_root, args.out / f"{kind}{workers}", sessions)
        records[config] = r
        extra = (f"; startup {r['with_startup'] - r['seconds']:.1f} s; {r['submitted']} tasks on "
                 f"{r['workers_used']} workers; task time {r['task_seconds']:.1f} s ({r['task_cpu_seconds']:.1f} CPU s); "
                 f"client merge {r['merge_seconds']:.1f} s ({r['merge_cpu_seconds']:.1f} CPU s)"
                 if kind == "dask" else "")
        print(f"{config}: {r['frames']} frames, {r['scenes']} scenes in {r['seconds']:.1f} s = "
              f"{r['frames'] / r['seconds']:.0f} frames/s; {r['cpu_seconds']:.0f} CPU s = "
              f"{r['cpu_seconds'] / r['frames'] * 1e3:.1f} ms CPU a frame{extra}; load {r['load']}", flush=True)
    reference = args.out / args.configs.split(",")[0].replace(":", "")
    for config in args.configs.split(",")[1:]:
        other = args.out / config.replace(":", "")
        diffs = [line for s in sessions for line in compare_session(reference / session_dirname(s),
                                                                   other / session_dirname(s))]
        print(f"compare_stores {reference.name} {other.name}: "
              f"{'identical (attributes except provenance.command)' if not diffs else diffs}")
    o = overhead(args.round_trips, args.raw_root, sessions[0])
    print(f"dask per task: no-op round trip {o['noop_ms']:.1f} ms; a scene's result ({o['result_bytes']:,} "
          f"bytes, {o['result_frames']} frames) {o['scene_result_ms']:.1f} ms", flush=True)
    if "dask:1" in records:
        d = records["dask:1"]
        # CPU time, not wall: the machine is shared; a worker core runs one scene task at a time.
        c_s = d["task_cpu_seconds"] / d["frames"]
        merge_s = d["merge_cpu_seconds"] / d["frames"]
        print(f"per frame (CPU): scene task {c_s * 1e3:.1f} ms (dask:1), client merge {merge_s * 1e3:.2f} ms")
        for label, frames, scenes in (("USCenes (96,000 frames, 110 scenes)", 96_000, 110),
                                      ("1,000 h (43.2 M frames, 1,000 one-hour logs)", 43_200_000, 1000)):
            cells = []
            for cores in (8, 64, 512):
                p = projection(c_s, o["scene_result_ms"] / 1e3, merge_s, frames, scenes, cores)
                clients = max(1, math.ceil(p["merge_s"] / p["compute_s"]))
                cells.append(f"N={cores}: compute {_hms(p['compute_s'])} (ideal {_hms(p['ideal_s'])}), "
                             f"one client's merge {_hms(p['merge_s'])}, wall {_hms(p['wall_s'])} with one "
                             f"client, {_hms(max(p['compute_s'], p['merge_s'] / clients))} with {clients}")
            print(f"{label}: " + "; ".join(cells))


if __name__ == "__main__":
    main()
