"""Exit codes mean something (issue 11, points 5 and 6).

- A session in which every frame is dropped (each cause of the fault tour) exits non-zero,
  says why, and writes no ``_SUCCESS``.
- A session writing under ``store.min_written_fraction`` of its frames is warned about in
  its summary line.
- Every entry of a session's folder is built or reported with the reason.
- ``qa`` exits with status 1 on a FAIL verdict, and never prints "nan" under PASS.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from helpers.wall_scene import CFG, OVERRIDES, Faults, write_session, write_wall_scene

from uscenes_tools import store
from uscenes_tools.build import build_session
from uscenes_tools.cli import main
from uscenes_tools.rosio import writer as log_writer

SET = [a for o in OVERRIDES for a in ("--set", o)]


def _build_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    try:
        main(["build-targets", "--session", "4", "--raw-root", str(tmp_path / "raw"), "--out", str(tmp_path / "out"),
              "--workers", "1", *SET])
        code = 0
    except SystemExit as exc:
        code = int(exc.code or 0)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _without_z(points: np.ndarray, intensity: np.ndarray | None = None, **kw: object) -> log_writer.EncodedCloud:
    """A cloud whose third coordinate is called ``range``: no ``z`` field."""
    cloud = log_writer_encode(points, intensity, **kw)
    fields = tuple(dataclasses.replace(f, name="range") if f.name == "z" else f for f in cloud.fields)
    return dataclasses.replace(cloud, fields=fields)


log_writer_encode = log_writer.encode_pointcloud2
ALL = tuple(range(40))
CAUSES = {
    "no_camera_info": (Faults(drop_topics=(CFG.topics.camera_info,)), "40 missing_camera_info",
                       "no camera info on /camera/camera_info"),
    "no_tf": (Faults(no_tf_static=True), "40 missing_extrinsics", "no static transform base_link -> sonar_link"),
    "clouds_all_nan": (Faults(nan_scans=ALL), "40 too_few_points", "40 scans on /sonar_node/point_cloud with no "
                                                                   "finite points"),
    "clouds_empty": (Faults(empty_scans=ALL), "40 too_few_points", "40 scans on /sonar_node/point_cloud with no "
                                                                   "finite points"),
    "clouds_without_z": (Faults(), "40 too_few_points", "field 'z' missing"),
    "images_not_jpeg": (Faults(bad_jpeg_frames=ALL), "40 undecodable_image", ""),
}


@pytest.mark.parametrize("cause", list(CAUSES))
def test_a_session_with_every_frame_dropped_fails_without_success(
        cause: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    faults, drops, problem = CAUSES[cause]
    if cause == "clouds_without_z":
        monkeypatch.setattr(log_writer, "encode_pointcloud2", _without_z)
    write_session(tmp_path / "raw", scenes=1, faults=faults)
    monkeypatch.undo()
    code, out, err = _build_cli(tmp_path, capsys)
    assert code != 0
    assert not (tmp_path / "out" / "session_04" / store.SUCCESS_NAME).exists()
    assert not (tmp_path / "out" / "session_04" / store.ZARR_NAME).exists()
    assert f"session_04: no frame written of 40 ({drops})" in err and problem in err
    assert f"no {store.SUCCESS_NAME} written" in err
    assert len([line for line in err.splitlines() if line.startswith("error:")]) == 1
    assert f"dropped {40:6d}  {drops.split()[1]}" in out  # the summary's reasons are printed


def test_a_session_of_another_that_fails_is_still_built(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_session(tmp_path / "raw", session=4, scenes=1, faults=Faults(no_tf_static=True))
    write_session(tmp_path / "raw", session=5, scenes=1)
    with pytest.raises(SystemExit) as info:
        main(["build-targets", "--session", "4,5", "--raw-root", str(tmp_path / "raw"), "--out",
              str(tmp_path / "out"), "--workers", "1", *SET])
    assert info.value.code == 2
    assert (tmp_path / "out" / "session_05" / store.SUCCESS_NAME).is_file()
    assert not (tmp_path / "out" / "session_04" / store.SUCCESS_NAME).exists()
    err = capsys.readouterr().err
    assert "error: session_04: no frame written of 40 (40 missing_extrinsics)" in err


def test_few_frames_written_warns_in_the_summary_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_session(tmp_path / "raw", scenes=1, faults=Faults(bad_jpeg_frames=tuple(range(30))))
    code, out, _ = _build_cli(tmp_path, capsys)
    assert code == 0 and (tmp_path / "out" / "session_04" / store.SUCCESS_NAME).is_file()
    first = out.splitlines()[0]
    assert first.startswith("session_04: 10 of 40 frames written")
    assert first.endswith("; warning: only 25 % written, under store.min_written_fraction = 0.5 "
                          "(the drops say why)")
    code, out, _ = _build_cli(tmp_path, capsys)  # the warning stays when up to date
    assert "up to date" in out and "warning: only 25 % written" in out


def test_enough_frames_written_does_not_warn(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_session(tmp_path / "raw", scenes=1, faults=Faults(bad_jpeg_frames=(1, 2)))
    code, out, _ = _build_cli(tmp_path, capsys)
    assert code == 0 and "38 of 40 frames written" in out and "warning" not in out


def test_every_entry_of_the_session_is_built_or_reported(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    session = write_session(tmp_path / "raw", scenes=2)
    write_wall_scene(session / "scene_03", "db3", seed=3)  # a rosbag2 directory ...
    (session / "scene_03" / "metadata.yaml").unlink()  # ... that lost its metadata.yaml
    (session / "notes.txt").write_text("dive log")
    shutil.copy(next((session / "scene_03").glob("*.db3")), session / "loose.db3")
    (session / ".DS_Store").write_bytes(b"")  # hidden: listed, in case a log is hidden
    (session / "scene_000.truth.npz").write_bytes(b"")  # a log's companion: ignored
    summary = build_session(4, tmp_path / "raw", tmp_path / "out", CFG, workers=1)
    assert summary.scenes == 3  # scene_03 is read from its storage file
    assert summary.skipped == (
        ".DS_Store: a hidden entry (its name starts with '.'); rename it to build it",
        "loose.db3: a .db3 file outside a rosbag2 directory (put it in a directory of its own)",
        "notes.txt: not a log (expected *.mcap, *.bag, *.sonar or a rosbag2 directory)",
    )
    shutil.rmtree(tmp_path / "out")
    code, out, _ = _build_cli(tmp_path, capsys)
    assert code == 0
    assert "  skipped notes.txt: not a log" in out and "  skipped loose.db3: " in out
    code, out, _ = _build_cli(tmp_path, capsys)  # also when up to date
    assert "up to date" in out and "  skipped loose.db3: " in out


def test_no_log_at_all_lists_what_was_skipped(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / "raw" / "session_04"
    (session / "scene_00").mkdir(parents=True)
    code, _, err = _build_cli(tmp_path, capsys)
    assert code == 2
    assert "no logs (*.mcap, *.bag, *.sonar, rosbag2 directories) in" in err
    assert "skipped scene_00/: a directory without metadata.yaml or *.db3 / *.mcap storage files" in err


# ---------------------------------------------------------------------------------------------
# qa


def _qa(made_root: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    try:
        main(["qa", "--session", "4", "--out", str(made_root / "targets"), "--raw-root", str(made_root / "raw"),
              "--set", "qa.gallery_frames=0"])
        code = 0
    except SystemExit as exc:
        code = int(exc.code or 0)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _pass_lines_have_no_nan(out: str) -> None:
    for line in out.splitlines():
        if line.strip().startswith("PASS"):
            assert "nan" not in line.lower(), line


def test_qa_fail_exits_non_zero(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from qa.handmade import make_handmade

    made = make_handmade(tmp_path)
    code, out, err = _qa(tmp_path, capsys)
    assert code == 0 and "QA verdict WARN" in out
    index = made.session_dir / "frames.parquet"  # the build "forgot" its clock correction
    table = pq.read_table(index)
    table = table.set_column(table.schema.get_field_index("flags"), "flags",
                             pa.array([[] for _ in range(table.num_rows)], pa.list_(pa.string())))
    pq.write_table(table, index)
    code, out, err = _qa(tmp_path, capsys)
    assert code == 1 and "QA verdict FAIL" in out
    assert err.strip() == "error: QA verdict FAIL for session_04 (clocks): see the failing checks above"
    _pass_lines_have_no_nan(out)


def test_qa_of_a_store_without_written_frames_fails_without_nan(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    from qa.handmade import SCENE, frame_rows, sector_and_visible, write_raw_log, write_store

    from uscenes_tools.config import load_pipeline

    cfg = load_pipeline()
    raw = tmp_path / "raw" / "session_04"
    raw.mkdir(parents=True)
    stamps, _ = write_raw_log(raw / f"{SCENE}.mcap", cfg)
    rows = [dataclasses.replace(r, row=-1, drop_reason=r.drop_reason or "missing_camera_info")
            for r in frame_rows(stamps, cfg)]
    sector, visible = sector_and_visible(cfg)
    write_store(tmp_path / "targets" / "session_04", raw / f"{SCENE}.mcap", rows,
                np.zeros((0, *cfg.grid.shape), np.uint8), visible, sector, cfg)
    code, out, _ = _qa(tmp_path, capsys)
    assert code == 1 and "QA verdict FAIL" in out
    assert "nan" not in out.lower()
    _pass_lines_have_no_nan(out)
    doc = json.loads((tmp_path / "targets" / "session_04" / "qa" / "qa.json").read_text())
    verdicts = {c["name"]: c["verdict"] for c in doc["checks"]}
    assert verdicts["alignment"] == verdicts["accumulation"] == verdicts["targets"] == "fail"
