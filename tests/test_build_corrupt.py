"""Bad input: each case is a clear error (file / topic / time / key) or a recorded drop, and a
failed build never leaves a session that looks complete."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from helpers.wall_scene import CFG, Faults, write_and_build, write_session

from uscenes_tools import store
from uscenes_tools.build import BuildSummary, EmptySessionError, build_session
from uscenes_tools.cli import main
from uscenes_tools.config import load_pipeline
from uscenes_tools.errors import ConfigError, FormatError, LogReadError

SCENE = "scene_000.mcap"


@pytest.fixture(scope="module")
def complete(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A clean raw session and its complete build, copied by the tests that damage them."""
    root = tmp_path_factory.mktemp("corrupt")
    write_and_build(root)
    return root


def _copy(complete: Path, tmp_path: Path) -> Path:
    shutil.copytree(complete, tmp_path, dirs_exist_ok=True)
    return tmp_path


def _assert_not_complete(out: Path) -> None:
    session_dir = out / "session_04"
    assert not (session_dir / store.SUCCESS_NAME).exists()
    with pytest.raises(FormatError, match="incomplete session|no targets.zarr"):
        store.TargetsReader(session_dir)


def _damage(path: Path, how: str) -> None:
    data = bytearray(path.read_bytes())
    if how == "truncate":
        data = data[: len(data) // 2]
    else:  # zero 256 bytes in the middle: inside a compressed chunk
        middle = len(data) // 2
        data[middle:middle + 256] = bytes(256)
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("how", ["truncate", "corrupt_chunk"])
def test_damaged_mcap_is_an_error_naming_the_file(complete: Path, tmp_path: Path, how: str) -> None:
    root = _copy(complete, tmp_path)
    _damage(root / "raw" / "session_04" / SCENE, how)
    with pytest.raises(LogReadError, match=rf"{SCENE}"):
        build_session(4, root / "raw", root / "out", CFG, workers=1)
    # The complete session that was there before is no longer presented as complete.
    _assert_not_complete(root / "out")


def test_damaged_log_in_a_worker_is_reported_the_same(complete: Path, tmp_path: Path) -> None:
    root = _copy(complete, tmp_path)
    _damage(root / "raw" / "session_04" / "scene_001.mcap", "truncate")
    shutil.rmtree(root / "out")
    with pytest.raises(LogReadError, match="scene_001.mcap"):
        build_session(4, root / "raw", root / "out", CFG, workers=2)
    _assert_not_complete(root / "out")
    assert not (root / "out" / "session_04" / "targets.zarr").exists()


@pytest.mark.parametrize("faults,message", [
    (Faults(drop_topics=(CFG.topics.sonar,)), r"required sonar topic /sonar_node/point_cloud is not in the log"),
    (Faults(image_as_raw=True), r"/camera/image_raw/compressed \(image\) has message type sensor_msgs/msg/Image, "
                                r"expected sensor_msgs/msg/CompressedImage"),
])
def test_missing_topic_and_wrong_type(tmp_path: Path, faults: Faults, message: str) -> None:
    write_session(tmp_path / "raw", scenes=1, faults=faults)
    with pytest.raises(LogReadError, match=message):
        build_session(4, tmp_path / "raw", tmp_path / "out", CFG, workers=1)
    _assert_not_complete(tmp_path / "out")


def _build_one(tmp_path: Path, faults: Faults) -> tuple[Path, BuildSummary]:
    write_session(tmp_path / "raw", scenes=1, faults=faults)
    summary = build_session(4, tmp_path / "raw", tmp_path / "out", CFG, workers=1)
    return tmp_path / "out" / "session_04", summary


def _reasons(session_dir: Path) -> list[str | None]:
    import pyarrow.parquet as pq

    return pq.read_table(session_dir / "frames.parquet").column("drop_reason").to_pylist()


@pytest.mark.parametrize("faults", [Faults(nan_scans=tuple(range(40))), Faults(empty_scans=tuple(range(40)))],
                         ids=["nan_only", "empty"])
def test_clouds_without_points_drop_frames_as_too_few_points(tmp_path: Path, faults: Faults) -> None:
    write_session(tmp_path / "raw", scenes=1, faults=faults)
    with pytest.raises(EmptySessionError) as info:  # nothing written: not made complete
        build_session(4, tmp_path / "raw", tmp_path / "out", CFG, workers=1)
    summary = info.value.summary
    assert summary.dropped == {"too_few_points": 40} and summary.frames_written == 0
    assert any("40 scans on /sonar_node/point_cloud with no finite points" in p for p in summary.problems)
    _assert_not_complete(tmp_path / "out")


def test_some_nan_scans_only_thin_the_window(tmp_path: Path) -> None:
    session_dir, _ = _build_one(tmp_path, Faults(nan_scans=(10, 11, 12)))
    reader = store.TargetsReader(session_dir)
    assert len(reader) == 40
    # Windows that contain the NaN scans use the other scans; nothing is dropped.
    assert min(reader.index.column("scans_used").to_pylist()) >= 4


def test_undecodable_jpeg_is_a_recorded_drop(tmp_path: Path) -> None:
    session_dir, _ = _build_one(tmp_path, Faults(bad_jpeg_frames=(3, 7)))
    reasons = _reasons(session_dir)
    assert [i for i, r in enumerate(reasons) if r] == [3, 7]
    assert reasons[3] == reasons[7] == "undecodable_image"
    assert len(store.TargetsReader(session_dir)) == 38


def test_non_monotonic_stamps_are_sorted_and_reported(tmp_path: Path) -> None:
    session_dir, _ = _build_one(tmp_path, Faults(swap_image_stamps=(5,)))
    reader = store.TargetsReader(session_dir)
    assert len(reader) == 40
    assert list(reader.stamp_ns) == sorted(reader.stamp_ns)
    image_clock = next(c for c in reader.attrs["clocks"] if c["topic"] == CFG.topics.image)
    assert image_clock["non_monotonic"] == 1


def test_missing_tf_static_drops_every_frame_with_the_reason(tmp_path: Path) -> None:
    write_session(tmp_path / "raw", scenes=1, faults=Faults(no_tf_static=True))
    with pytest.raises(EmptySessionError) as info:
        build_session(4, tmp_path / "raw", tmp_path / "out", CFG, workers=1)
    summary = info.value.summary
    assert summary.dropped == {"missing_extrinsics": 40}
    assert any("no static transform base_link -> sonar_link in /tf_static" in p for p in summary.problems)


def test_unknown_pipeline_key_names_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ConfigError, match=r"accumulate: unknown key\(s\) 'num_pionts'"):
        load_pipeline("uscenes", ["accumulate.num_pionts=10"])
    with pytest.raises(SystemExit) as exit_info:
        main(["build-targets", "--session", "4", "--raw-root", str(tmp_path), "--out", str(tmp_path / "o"),
              "--set", "accumulate.num_pionts=10"])
    assert exit_info.value.code == 2
    assert "num_pionts" in capsys.readouterr().err


def test_unknown_session_names_the_valid_ones(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["build-targets", "--session", "9", "--raw-root", str(tmp_path), "--out", str(tmp_path / "o")])
    assert exit_info.value.code == 2
    assert "unknown session 9; sessions are 2, 3, 4, 5, 6, 7, 8" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
