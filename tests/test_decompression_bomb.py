"""A decompression bomb: a 4-MB MCAP whose one zstd chunk inflates to a 768 MiB PointCloud2.
The build, in a subprocess, peaks within 64 MiB of the same build without it (the chunk is
never inflated), and its summary says what was dropped and why. The peak is the build
process's own (``VmHWM``);
``setrlimit`` cannot test this (Linux ignores RLIMIT_RSS; RLIMIT_AS trips on what numba,
torch and open3d reserve)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from helpers.wall_scene import CFG, OVERRIDES, write_wall_scene

from uscenes_tools.sim.hostile import with_decompression_bomb

BOMB_BYTES = 768 << 20
MIB = 1 << 20
_BUILD = """
import json, sys
from pathlib import Path
from uscenes_tools.build import build_session
from uscenes_tools.config import load_pipeline
raw, out, overrides = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
summary = build_session(4, Path(raw), Path(out), load_pipeline("uscenes", overrides), workers=1)
# VmHWM, the peak of this process's own memory: ru_maxrss would include the parent's at the
# fork (Linux keeps the high-water mark across exec), here pytest's with its 768 MiB buffer
hwm = next(line for line in open("/proc/self/status") if line.startswith("VmHWM:"))
print(json.dumps({"rss_kib": int(hwm.split()[1]),
                  "written": summary.frames_written, "problems": list(summary.problems)}))
"""


def _build(raw: Path, out: Path) -> dict:
    result = subprocess.run([sys.executable, "-c", _BUILD, str(raw), str(out), json.dumps(OVERRIDES)],
                            capture_output=True, text=True, check=True, timeout=300)
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_bomb_stays_within_64_mib_of_a_normal_build_and_says_why(tmp_path: Path) -> None:
    clean = write_wall_scene(tmp_path / "clean" / "session_04" / "scene_000.mcap", seconds=2.0)
    bombed = tmp_path / "bombed" / "session_04" / "scene_000.mcap"
    with_decompression_bomb(clean, bombed, CFG.topics.sonar, BOMB_BYTES)
    assert bombed.stat().st_size < 8 * MIB
    normal, attacked = (_build(tmp_path / name, tmp_path / f"out_{name}")
                        for name in ("clean", "bombed"))
    assert attacked["written"] == normal["written"] > 0
    assert (attacked["rss_kib"] - normal["rss_kib"]) * 1024 < 64 * MIB, (normal, attacked)
    (line,) = [p for p in attacked["problems"] if "decompresses to 768 MiB" in p]
    assert f"on {CFG.topics.sonar} skipped: their chunk decompresses past the reader's limit" in line
