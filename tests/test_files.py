"""Shared file utilities: atomic writes, log hashing, scene names (one definition for build and QA)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from uscenes_tools.files import atomic_output, scene_name, sha256_of, write_json_atomic
from uscenes_tools.qa.inputs import scene_logs


def test_atomic_output_replaces_only_on_success(tmp_path: Path) -> None:
    target = tmp_path / "a.json"
    write_json_atomic(target, {"b": 1, "a": 2})
    assert target.read_text() == '{\n "a": 2,\n "b": 1\n}\n'
    with pytest.raises(RuntimeError), atomic_output(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed mid-write")
    assert json.loads(target.read_text()) == {"a": 2, "b": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]  # no temporary left


def test_scene_names_and_hashes(tmp_path: Path) -> None:
    log = tmp_path / "scene_000.mcap"
    log.write_bytes(b"x")
    bag2 = tmp_path / "dive_3.db3"  # a rosbag2 directory whose name has a suffix
    bag2.mkdir()
    (bag2 / "metadata.yaml").write_text("m")
    (bag2 / "dive_3_0.db3").write_bytes(b"y")
    assert scene_name(log) == "scene_000" and scene_name(bag2) == "dive_3.db3"
    assert sha256_of(bag2) == sha256_of(bag2) != sha256_of(log)


def test_qa_finds_a_suffixed_rosbag2_directory_by_the_build_name(tmp_path: Path) -> None:
    bag2 = tmp_path / "dive_3.db3"
    bag2.mkdir()
    (bag2 / "metadata.yaml").write_text("m")
    attrs = {"scenes": [scene_name(bag2)],
             "provenance": {"inputs": [{"path": str(bag2), "size": 1, "sha256": sha256_of(bag2)}]}}
    (found,) = scene_logs(attrs, None)
    assert found.scene == "dive_3.db3" and found.path == bag2
