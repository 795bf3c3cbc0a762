"""An output that cannot be written (issue 11, point 9): a full disk or ``--out`` naming a
regular file is one clear line (no traceback), and leaves no partial file beside the kept
parts; the next run, with space, resumes from those parts to the same arrays."""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr.storage
from helpers.wall_scene import CFG, OVERRIDES, assert_same_arrays, write_and_build

import uscenes_tools
from uscenes_tools import store
from uscenes_tools.build import build_session
from uscenes_tools.cli import main

ENOSPC = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("output")
    return root / "raw", write_and_build(root, "ref")


def _argv(raw: Path, out: Path) -> list[str]:
    argv = ["build-targets", "--session", "4", "--raw-root", str(raw), "--out", str(out), "--workers", "1"]
    return argv + [arg for item in OVERRIDES for arg in ("--set", item)]


def _run_failing(raw: Path, out: Path, capsys: pytest.CaptureFixture[str]) -> str:
    """Run the CLI, expecting exit status 2 and one error line; returns that line."""
    with pytest.raises(SystemExit) as exit_info:
        main(_argv(raw, out))
    assert exit_info.value.code == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, errors
    return errors[0]


def _leftovers(session_dir: Path) -> list[str]:
    """Everything in the session directory but the lock and finished parts."""
    names = [p.relative_to(session_dir).as_posix() for p in session_dir.rglob("*")]
    return sorted(n for n in names if n not in (".lock", ".parts") and not
                  (n.startswith(".parts/") and n.endswith((".npz", ".json")) and "tmp" not in n))


def test_disk_full_while_merging_is_one_line_and_leaves_only_parts(
        reference: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    raw, ref = reference
    real_set = zarr.storage.LocalStore.set
    written: list[str] = []

    async def fill_up(self: zarr.storage.LocalStore, key: str, value: object) -> None:
        if key.startswith("grid/c/"):
            if len(written) == 2:  # the third grid shard: while merging the second scene
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(Path(str(self.root)) / key))
            written.append(key)
        await real_set(self, key, value)

    monkeypatch.setattr(zarr.storage.LocalStore, "set", fill_up)
    line = _run_failing(raw, tmp_path, capsys)
    session_dir = tmp_path / "session_04"
    assert line.startswith(f"error: cannot write {session_dir}/.targets.zarr.tmp/")
    assert line.endswith(f"No space left on device (ENOSPC); free space (or pass another --out) and re-run "
                         f"`uscenes-tools build-targets`; scenes already finished are kept in {session_dir / '.parts'} and reused")
    assert _leftovers(session_dir) == []
    assert sorted(p.name for p in (session_dir / ".parts").iterdir()) == [
        "scene_000.json", "scene_000.npz", "scene_001.json", "scene_001.npz"]
    monkeypatch.undo()
    summary = build_session(4, raw, tmp_path, CFG, workers=1)
    assert summary.scenes_reused == 2
    assert_same_arrays(ref, session_dir)


def test_disk_full_while_writing_a_part_leaves_no_partial_part(
        reference: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    raw, ref = reference
    real_savez = np.savez
    calls: list[int] = []

    def fill_up(file, **arrays):  # the second scene's part: some bytes, then the disk is full
        calls.append(1)
        if len(calls) == 2:
            file.write(b"PK\x03\x04 partial")
            raise ENOSPC
        real_savez(file, **arrays)

    monkeypatch.setattr(np, "savez", fill_up)
    line = _run_failing(raw, tmp_path, capsys)
    session_dir = tmp_path / "session_04"
    assert line.startswith(f"error: cannot write {session_dir}: No space left on device (ENOSPC)")
    assert _leftovers(session_dir) == []
    assert sorted(p.name for p in (session_dir / ".parts").iterdir()) == ["scene_000.json", "scene_000.npz"]
    monkeypatch.undo()
    assert build_session(4, raw, tmp_path, CFG, workers=1).scenes_reused == 1
    assert_same_arrays(ref, session_dir)


def test_a_real_full_tmpfs(reference: tuple[Path, Path], tmp_path: Path) -> None:
    """A 1 MiB tmpfs, mounted in a private user + mount namespace (no privileges needed where
    the kernel allows unprivileged user namespaces; skipped where it does not)."""
    raw, _ = reference
    if shutil.which("unshare") is None:
        pytest.skip("no unshare(1): cannot mount a tmpfs without privileges here")
    probe = subprocess.run(["unshare", "-rm", "sh", "-c", f"mount -t tmpfs -o size=1m tmpfs {tmp_path}"],
                           capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs in a user namespace here: {probe.stderr.strip()}")
    package_root = str(Path(uscenes_tools.__file__).resolve().parents[1])
    out = tmp_path / "out"
    build = " ".join([sys.executable, "-m", "uscenes_tools.cli", *_argv(raw, out)])
    script = (f"mount -t tmpfs -o size=1m tmpfs {tmp_path} && mkdir {out} && "
              f"PYTHONPATH={package_root} {build} 2>&1; echo rc=$?; find {out} | sort")
    result = subprocess.run(["unshare", "-rm", "sh", "-c", script], capture_output=True, text=True, timeout=300)
    lines = result.stdout.splitlines()
    assert "rc=2" in lines, result.stdout
    errors = [line for line in lines if line.startswith("error:")]
    assert len(errors) == 1 and "No space left on device (ENOSPC)" in errors[0], result.stdout
    assert "Traceback" not in result.stdout
    files = [line for line in lines if line.startswith(str(out / "session_04"))]
    assert all(not Path(f).name.startswith(".") or Path(f).name in (".lock", ".parts") for f in files), files
    assert not any(store.SUCCESS_NAME in f or "tmp" in Path(f).name for f in files), files


def test_out_naming_a_regular_file_is_one_line(reference: tuple[Path, Path], tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    raw, _ = reference
    not_a_dir = tmp_path / "targets"
    not_a_dir.write_text("a file\n")
    line = _run_failing(raw, not_a_dir, capsys)
    assert line == (f"error: cannot write {not_a_dir}/session_04: {not_a_dir} is a file, not a directory; "
                    "pass --out a directory (it is created if missing)")
    assert not_a_dir.read_text() == "a file\n"
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "session_04").write_text("")  # the session directory itself a file
    line = _run_failing(raw, tmp_path / "out", capsys)
    assert f"{tmp_path / 'out' / 'session_04'} is a file, not a directory" in line
