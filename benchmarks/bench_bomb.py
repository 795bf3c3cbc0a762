"""Peak memory of build-targets on a decompression bomb, against the same build without it.

A simulated scene (``uscenes-tools synth``) is copied into a second session with one extra
message on the sonar topic: a PointCloud2 of 768 MiB of zeros, which zstd packs into a few MiB.
Each build runs in its own process (``--workers 1``) and reports its peak memory (``VmHWM``). With
``--no-limit`` a third build raises the reader's chunk limit past the bomb, to show what the
limit saves.

    python benchmarks/bench_bomb.py --seconds 5 --no-limit
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from uscenes_tools.config import load_pipeline
from uscenes_tools.sim.hostile import with_decompression_bomb

MIB = 1 << 20
_BUILD = """
import json, sys
from pathlib import Path
from uscenes_tools.build import build_session
from uscenes_tools.rosio.source import ReaderOptions
raw, out, chunk_mib = sys.argv[1], sys.argv[2], int(sys.argv[3])
summary = build_session(4, Path(raw), Path(out), workers=1,
                        reader=ReaderOptions(max_chunk_bytes=chunk_mib << 20))
# VmHWM: this process's own peak; ru_maxrss would include the parent's at the fork
hwm = next(line for line in open("/proc/self/status") if line.startswith("VmHWM:"))
print(json.dumps({"rss_mib": round(int(hwm.split()[1]) / 1024),
                  "written": summary.frames_written,
                  "dropped_why": [p for p in summary.problems if "decompresses" in p]}))
"""


def build(raw: Path, out: Path, chunk_mib: int) -> dict:
    start = time.perf_counter()
    result = subprocess.run([sys.executable, "-c", _BUILD, str(raw), str(out), str(chunk_mib)],
                            capture_output=True, text=True, check=True)
    report = json.loads(result.stdout.strip().splitlines()[-1])
    report["wall_s"] = round(time.perf_counter() - start, 1)
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="length of the simulated scene")
    parser.add_argument("--bomb-mib", type=int, default=768)
    parser.add_argument("--no-limit", action="store_true",
                        help="also build the bomb with the chunk limit above it")
    args = parser.parse_args()
    topic = load_pipeline().topics.sonar
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        subprocess.run(["uscenes-tools", "synth", "--out", str(root / "clean"), "--sessions", "4",
                        "--scenes-per-session", "1", "--seconds", str(args.seconds),
                        "--no-progress"], check=True, capture_output=True)
        (clean,) = (root / "clean" / "session_04").glob("*.mcap")
        bombed = root / "bombed" / "session_04" / clean.name
        with_decompression_bomb(clean, bombed, topic, args.bomb_mib * MIB)
        print(f"log: {clean.stat().st_size / MIB:.1f} MiB clean, {bombed.stat().st_size / MIB:.1f} "
              f"MiB with the {args.bomb_mib} MiB bomb")
        runs = [("clean", root / "clean", 512), ("bomb, default limits", root / "bombed", 512)]
        if args.no_limit:
            runs.append(("bomb, --max-chunk-mib above it", root / "bombed", 4 * args.bomb_mib))
        for k, (name, raw, chunk_mib) in enumerate(runs):
            print(f"{name}: {json.dumps(build(raw, root / f'out{k}', chunk_mib))}")


if __name__ == "__main__":
    main()
