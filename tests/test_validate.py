"""validate: a clean build passes; every kind of damage is found and listed."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import zarr
from helpers.wall_scene import CFG, write_session

from uscenes_tools import store
from uscenes_tools.build import build_session
from uscenes_tools.cli import main
from uscenes_tools.validate import validate_session


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("validate")
    write_session(root / "raw", scenes=1)
    build_session(4, root / "raw", root / "out", CFG, workers=1)
    return root / "out" / "session_04"


@pytest.fixture
def session(clean: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "session_04"
    shutil.copytree(clean, copy)
    return copy


def _problems(session: Path) -> list[str]:
    report = validate_session(session)
    assert not report.ok
    return list(report.problems)


def test_clean_session_passes(clean: Path, capsys: pytest.CaptureFixture[str]) -> None:
    report = validate_session(clean)
    assert report.ok, report.problems
    assert report.num_frames == 40
    assert {"attributes", "arrays", "index", "targets", "images", "poses"} <= set(report.checks)
    main(["validate", str(clean)])
    assert capsys.readouterr().out.startswith(f"OK {clean}: 40 frames")


def test_corrupted_shard_is_found(session: Path, capsys: pytest.CaptureFixture[str]) -> None:
    shard = sorted((session / "targets.zarr" / "grid" / "c").rglob("*"))
    shard = next(p for p in shard if p.is_file())
    data = bytearray(shard.read_bytes())
    data[len(data) // 3] ^= 0xFF
    shard.write_bytes(bytes(data))
    problems = _problems(session)
    assert any(p.startswith(f"arrays: {session / 'targets.zarr'}: array 'grid': shard file {shard} (frames 0..15) "
                            "does not decode (") and "checksum" in p for p in problems), problems
    with pytest.raises(SystemExit) as exit_info:
        main(["validate", str(session)])
    assert exit_info.value.code == 1
    assert "violation(s)" in capsys.readouterr().err


def test_inconsistent_masks_are_found(session: Path) -> None:
    group = zarr.open_group(session / "targets.zarr", mode="r+")
    observed = group["observed"][3]
    observed[0, 0] = not observed[0, 0]
    group["observed"][3] = observed
    visible = group["visible"][5]
    visible[0, :] = True  # row x in [0, 0.1): inside the sector only near the centre line
    group["visible"][5] = visible
    grid = group["grid"][6]
    grid[10, 10] = 7
    group["grid"][6] = grid
    problems = _problems(session)
    assert any(p.startswith("targets: frame 3: observed != free | occupied in 1 cells") for p in problems)
    assert any(p.startswith("targets: frame 5: visible outside the sector") for p in problems)
    assert any(p.startswith("targets: frame 6: grid values [7] not in 0/1/2") for p in problems)


def test_index_mismatches_are_found(session: Path) -> None:
    table = pq.read_table(session / "frames.parquet")
    frac = table.column("frac_free").to_numpy(zero_copy_only=False).copy()
    frac[2] += 0.25
    table = table.set_column(table.schema.get_field_index("frac_free"), table.schema.field("frac_free"),
                             pa.array(frac, pa.float32()))
    reasons = table.column("drop_reason").to_pylist()
    reasons[4] = "because"  # a written frame with a reason, and not a known one
    table = table.set_column(table.schema.get_field_index("drop_reason"), table.schema.field("drop_reason"),
                             pa.array(reasons, pa.string()))
    pq.write_table(table.slice(0, table.num_rows - 1), session / "frames.parquet")
    problems = _problems(session)
    assert any("frame 2: index frac_free" in p for p in problems)
    assert any("index row 4: row 4 with drop_reason 'because'" in p for p in problems)
    assert any("written rows are not 0..39 once each (39 rows" in p for p in problems)
    assert any("attrs.drops {} but the index drops {'because': 1}" in p for p in problems)


def test_bad_image_and_offsets_are_found(session: Path) -> None:
    group = zarr.open_group(session / "targets.zarr", mode="r+")
    offsets = group["rgb_offsets"][...]
    group["rgb_bytes"][offsets[8]:offsets[8] + 4] = np.frombuffer(b"junk", np.uint8)
    problems = _problems(session)
    assert any(p.startswith("images: frame 8: image does not decode") for p in problems)
    offsets[10] = offsets[9]
    group["rgb_offsets"][...] = offsets
    assert any("frame 9: rgb_offsets not increasing" in p for p in _problems(session))


def test_attributes_and_completeness_are_checked(session: Path) -> None:
    group = zarr.open_group(session / "targets.zarr", mode="r+")
    group.attrs["codes"] = {"unknown": 0, "free": 1}
    (session / store.SUCCESS_NAME).unlink()
    problems = _problems(session)
    assert any("_SUCCESS missing" in p for p in problems)
    assert any(p.startswith("attributes: attrs.codes") for p in problems)
    group.attrs["format_version"] = 9
    assert any("format_version 9" in p for p in _problems(session))


def test_sector_and_pose_checks(session: Path) -> None:
    group = zarr.open_group(session / "targets.zarr", mode="r+")
    sector = group["sector"][...]
    sector[50, 75] = not sector[50, 75]
    group["sector"][...] = sector
    T = group["T_world_ref"][...]
    T[1, :3, :3] *= 2.0
    group["T_world_ref"][...] = T
    problems = _problems(session)
    assert any("sector differs from the polar definition in 1 cells" in p for p in problems)
    assert any("frame 1: T_world_ref is not a rigid transform" in p for p in problems)


def test_many_violations_are_capped_but_counted(session: Path) -> None:
    group = zarr.open_group(session / "targets.zarr", mode="r+")
    group["observed"][...] = ~group["observed"][...]
    problems = _problems(session)
    assert sum(p.startswith("targets: frame") for p in problems) == 10
    assert "targets: ... and 30 more" in problems
