"""A store that says it is complete is complete (issue 11, points 2, 3, 10, 11).

- every shard file the shapes imply exists, so a deleted one is an error, never zeros;
- a chunk failing its checksum names the array, the shard file and the frames it holds;
- "up to date" verifies the manifest in ``_SUCCESS``: a deleted or damaged file is rebuilt;
- stale parts of a complete build are removed by the next run.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from helpers.wall_scene import CFG, assert_same_arrays, write_and_build
from test_store import _block

from uscenes_tools import store
from uscenes_tools.build import SceneJob, build_scene, build_session, discover_scenes
from uscenes_tools.cli import main
from uscenes_tools.config import StoreConfig
from uscenes_tools.errors import DamagedStoreError, FormatError
from uscenes_tools.validate import validate_session

# CFG: 2 scenes x 40 frames, 16 frames per shard -> shards c/0 .. c/4 of every grid array.


@pytest.fixture(scope="module")
def complete(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Raw logs and their complete build (``out/session_04``); tests damage copies."""
    root = tmp_path_factory.mktemp("integrity")
    write_and_build(root)
    return root


def _copy(complete: Path, tmp_path: Path) -> Path:
    """A copy of raw + out that keeps mtimes (so the copy is up to date, as the original)."""
    shutil.copytree(complete, tmp_path, dirs_exist_ok=True)
    return tmp_path / "out" / "session_04"


def _flip_bytes(path: Path) -> None:
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 8] = bytes(b ^ 0xFF for b in data[middle:middle + 8])
    path.write_bytes(bytes(data))


def test_every_shard_is_written_even_all_fill_value(tmp_path: Path) -> None:
    """zarr skips a shard equal to the fill value; ours must exist so that a missing one is
    damage. A block whose ``visible`` and ``scene_index`` are all zero still has its files."""
    block, _ = _block(0, 4, seed=1)
    block = dataclasses.replace(block, arrays={**block.arrays, "visible": np.zeros_like(block.visible)})
    attrs = store.make_attrs(session=4, scenes=["a"], num_frames=4, cfg=CFG,
                             provenance={"inputs": [], "code_version": "t", "command": "t"})
    writer = store.TargetsWriter(tmp_path / store.ZARR_NAME, grid=CFG.grid,
                                 sector=np.zeros(CFG.grid.shape, bool), store_cfg=StoreConfig(frames_per_shard=2))
    writer.append(block)
    writer.close(attrs)
    for key in ("visible/c/0/0/0", "visible/c/1/0/0", "scene_index/c/0", "sector/c/0/0"):
        assert (tmp_path / store.ZARR_NAME / key).is_file(), key


def test_complete_build_has_every_shard_and_a_manifest(complete: Path) -> None:
    session_dir = complete / "out" / "session_04"
    reader = store.TargetsReader(session_dir)
    assert reader.store.missing_shards() == []
    manifest = store.read_success(session_dir)["manifest"]
    assert "frames.parquet" in manifest["files"] and "targets.zarr/grid/c/4/0/0" in manifest["files"]
    assert store.manifest_problems(session_dir, manifest, content="all") == []
    report = validate_session(session_dir)
    assert report.ok and "manifest" in report.checks


@pytest.mark.parametrize("array,key,frames", [
    ("visible", "c/1/0/0", "frames 16..31"),
    ("grid", "c/4/0/0", "frames 64..79"),
    ("scene_index", "c/0", "frames 0..79"),
    ("rgb_bytes", "c/0", "image bytes"),
])
def test_deleted_shard_is_an_error_not_zeros(complete: Path, tmp_path: Path, array: str, key: str,
                                             frames: str) -> None:
    """One message (``DamagedStoreError``) whoever finds the shard missing: the reader on open,
    the reader on a read after open, validate."""
    session_dir = _copy(complete, tmp_path)
    opened = store.TargetsReader(session_dir)
    shard = session_dir / "targets.zarr" / array / key
    shard.unlink()
    message = (rf"{session_dir / 'targets.zarr'}: array '{array}': shard file {shard} \({frames}[^)]*\) is missing "
               r"\(zarr would read it as zeros\); expected every shard file that the array's shape implies, "
               r"each decoding with matching checksums; the store is damaged: "
               r"re-run `uscenes-tools build-targets` to rebuild it$")
    if array != "scene_index":  # read at open: the others are read on demand
        with pytest.raises(DamagedStoreError, match=message):
            opened.read_block(0, 80)  # deleted after open: still not zeros
    report = validate_session(session_dir)
    assert sum(bool(re.fullmatch("arrays: " + message, p)) for p in report.problems) == 1, report.problems
    assert any(p.startswith("manifest: targets.zarr/" + f"{array}/{key} missing") for p in report.problems)
    with pytest.raises(DamagedStoreError, match=message):
        store.TargetsReader(session_dir)


def test_damaged_shard_names_array_path_and_frames(complete: Path, tmp_path: Path) -> None:
    session_dir = _copy(complete, tmp_path)
    shard = session_dir / "targets.zarr" / "grid" / "c" / "2" / "0" / "0"
    _flip_bytes(shard)
    reader = store.TargetsReader(session_dir)  # same sizes: found when the chunk is read
    message = (rf"array 'grid': shard file {shard} \(frames 32\.\.47\) does not decode \(.*checksum.*\); "
               r"expected every shard file .*re-run `uscenes-tools build-targets` to rebuild it")
    with pytest.raises(DamagedStoreError, match=message):
        reader.read_block(32, 48)
    with pytest.raises(DamagedStoreError, match=message):
        reader.read_block(0, 80)  # a read over many shards still names the damaged one
    with pytest.raises(DamagedStoreError, match=message):
        reader.targets(40)
    np.testing.assert_array_equal(reader.targets(3)[0], store.TargetsReader(complete / "out" / "session_04").targets(3)[0])
    problems = validate_session(session_dir).problems
    assert any(re.match("arrays: .*" + message, p) for p in problems), problems
    assert any(p == "manifest: targets.zarr/grid/c/2/0/0 changed since the build (sha256 differs)" for p in problems)


def test_damaged_image_shard_names_its_frames(complete: Path, tmp_path: Path) -> None:
    session_dir = _copy(complete, tmp_path)
    shard = session_dir / "targets.zarr" / "rgb_bytes" / "c" / "0"
    _flip_bytes(shard)
    reader = store.TargetsReader(session_dir)
    with pytest.raises(DamagedStoreError, match=rf"array 'rgb_bytes': shard file {shard} \(image bytes 0\.\.\d+, "
                                                r"frames 0\.\.79\) does not decode"):
        reader.read_block(0, 80)


def test_damaged_store_error_is_a_format_error_built_from_its_fields() -> None:
    """Callers and the CLI catch ``FormatError``; the fields survive pickling (a reader in a
    data-loader worker raises it in another process)."""
    error = DamagedStoreError("out/session_04/targets.zarr", "visible", "c/1/0/0", "frames 16..31",
                              "is missing (zarr would read it as zeros)", others=2)
    assert isinstance(error, FormatError)
    assert str(error).startswith("out/session_04/targets.zarr: array 'visible': shard file "
                                 "out/session_04/targets.zarr/visible/c/1/0/0 (frames 16..31) is missing "
                                 "(zarr would read it as zeros), and 2 other shard file(s) of the store likewise; ")
    copy = pickle.loads(pickle.dumps(error))
    assert str(copy) == str(error) and (copy.array, copy.shard, copy.others) == ("visible", "c/1/0/0", 2)


def test_arrays_shorter_than_the_index_are_refused(complete: Path, tmp_path: Path) -> None:
    import zarr

    session_dir = _copy(complete, tmp_path)
    zarr.open_group(session_dir / "targets.zarr", mode="r+")["visible"].resize((64, *CFG.grid.shape))
    with pytest.raises(FormatError, match=r"arrays disagree with the format, num_frames 80 and the grid: "
                                          r"visible: shape \(64, 100, 150\), expected \(80, 100, 150\)"):
        store.TargetsReader(session_dir)


@pytest.mark.parametrize("damage", ["frames.parquet", "targets.zarr/grid/zarr.json", "targets.zarr/zarr.json",
                                    "flip:targets.zarr/visible/c/1/0/0", "truncate:targets.zarr/grid/c/0/0/0"])
def test_up_to_date_verifies_the_manifest_and_repairs(complete: Path, tmp_path: Path, damage: str) -> None:
    session_dir = _copy(complete, tmp_path)
    how, _, rel = damage.rpartition(":")
    path = session_dir / rel
    if how == "flip":
        _flip_bytes(path)
    elif how == "truncate":
        path.write_bytes(path.read_bytes()[:-100])
    else:
        path.unlink()
    said: list[str] = []
    summary = build_session(4, tmp_path / "raw", tmp_path / "out", CFG, workers=1, notify=said.append)
    assert not summary.up_to_date and summary.frames_written == 80
    assert any(rel in m and "rebuilding it" in m for m in said), said
    assert_same_arrays(complete / "out" / "session_04", session_dir)
    assert validate_session(session_dir).ok
    assert build_session(4, tmp_path / "raw", tmp_path / "out", CFG, workers=1).up_to_date


def test_an_untouched_or_touched_copy_is_up_to_date(complete: Path, tmp_path: Path) -> None:
    session_dir = _copy(complete, tmp_path)
    shard = session_dir / "targets.zarr" / "grid" / "c" / "1" / "0" / "0"
    os.utime(shard, ns=(1, 1))  # another mtime, same bytes: hashed, found equal
    said: list[str] = []
    assert build_session(4, tmp_path / "raw", tmp_path / "out", CFG, workers=1, notify=said.append).up_to_date
    assert said == []


def test_stale_parts_of_a_complete_build_are_removed(complete: Path, tmp_path: Path) -> None:
    """A kill between ``_SUCCESS`` and the clean-up leaves ``.parts`` (and possibly the old
    store moved aside): the next run, finding the session up to date, removes them."""
    session_dir = _copy(complete, tmp_path)
    parts = session_dir / ".parts"
    parts.mkdir()
    for scene in discover_scenes(tmp_path / "raw", 4):
        build_scene(SceneJob(4, scene, CFG, parts))
    (session_dir / ".targets.zarr.old.tmp").mkdir()
    summary = build_session(4, tmp_path / "raw", tmp_path / "out", CFG, workers=1)
    assert summary.up_to_date
    assert not parts.exists() and not (session_dir / ".targets.zarr.old.tmp").exists()
    assert sorted(p.name for p in session_dir.iterdir()) == [".lock", "_SUCCESS", "frames.parquet", "targets.zarr"]


def test_validate_on_a_missing_path_says_it_does_not_exist(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "out" / "session_04"
    report = validate_session(missing)
    assert report.problems == (f"completeness: {missing} does not exist; pass the session directory that "
                               "build-targets wrote (OUT/session_NN)",)
    with pytest.raises(SystemExit) as exit_info:
        main(["validate", str(missing)])
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert "does not exist" in err and "did not finish" not in err
    with pytest.raises(FormatError, match=f"{missing} does not exist"):
        store.TargetsReader(missing)
