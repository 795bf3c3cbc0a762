"""``benchmarks/gpu_check.py`` in its CPU smoke mode, imported without the data stack (the lent
GPU machine has no zarr, mcap, rosbags, open3d or jsonschema)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BLOCKED = ("zarr", "mcap", "rosbags", "open3d", "jsonschema")


@pytest.mark.slow
def test_gpu_check_smoke_mode_runs_without_the_data_stack() -> None:
    launcher = ("import runpy, sys\n"
                f"for name in {BLOCKED!r}:\n    sys.modules[name] = None\n"
                f"sys.argv = ['gpu_check.py', '--device', 'cpu', '--steps', '2']\n"
                f"runpy.run_path({str(ROOT / 'benchmarks' / 'gpu_check.py')!r}, run_name='__main__')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    result = subprocess.run([sys.executable, "-c", launcher], capture_output=True, text=True, timeout=900, env=env,
                            cwd=ROOT)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    out = result.stdout
    for config in ("tiny", "tiny_surroundocc", "tiny_gaussianformer"):
        assert f"| {config} |" in out
    assert "torchrun --nproc_per_node 1 (DDP, tiny): ok" in out
