"""What a session folder holds that is not a log is listed with a reason, never a traceback:
symlink loops, dangling links, odd names (``..mcap``), hidden files. A rosbag2 directory
whose metadata.yaml is lost is a log (read from its storage files)."""

from __future__ import annotations

import shutil
from pathlib import Path

from uscenes_tools.build import discover_scenes, skipped_inputs

DATA = Path(__file__).resolve().parent / "data" / "rosbag2"


def test_odd_entries_are_listed_as_skipped(tmp_path: Path) -> None:
    session = tmp_path / "session_04"
    session.mkdir()
    shutil.copytree(DATA / "sqlite3" / "no_metadata_split", session / "lost_metadata")
    (session / "loop").symlink_to(session / "loop")
    (session / "dangling.mcap").symlink_to(tmp_path / "nowhere.mcap")
    (session / "..mcap").write_bytes(b"")
    (session / ".DS_Store").write_bytes(b"")
    assert [s.name for s in discover_scenes(tmp_path, 4)] == ["lost_metadata"]
    skipped = dict(line.split(": ", 1) for line in skipped_inputs(tmp_path, 4))
    assert skipped["loop"].startswith("cannot be read (")
    assert skipped["dangling.mcap"].startswith("cannot be read (")
    assert skipped["..mcap"].startswith("a hidden entry")
    assert skipped[".DS_Store"].startswith("a hidden entry")
