"""Store round trip: TargetsWriter -> frames.parquet -> _SUCCESS -> TargetsReader."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr
from helpers.frame_cameras import level_camera

from uscenes_tools import store
from uscenes_tools.config import PipelineConfig, StoreConfig
from uscenes_tools.errors import FormatError
from uscenes_tools.package_data import load_schema

CFG = PipelineConfig()
X, Y = CFG.grid.shape


def _jpeg(seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    ok, buf = cv2.imencode(".jpg", rng.integers(0, 255, (24, 32, 3), dtype=np.uint8))
    assert ok
    return buf.tobytes()


def _block(start: int, n: int, seed: int) -> tuple[store.TargetsBlock, list[bytes]]:
    rng = np.random.default_rng(seed)
    grid = rng.integers(0, 3, (n, X, Y), dtype=np.uint8)
    images = [_jpeg(seed * 1000 + k) for k in range(n)]
    offsets = np.cumsum([0, *[len(b) for b in images]]).astype(np.int64)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.arange(start, start + n)
    block = store.TargetsBlock(start=start, arrays=dict(
        grid=grid, observed=grid > 0, visible=rng.random((n, X, Y)) < 0.3,
        rgb_bytes=np.frombuffer(b"".join(images), np.uint8), rgb_offsets=offsets,
        stamp_ns=np.arange(start, start + n, dtype=np.int64) * 100_000_000,
        T_world_ref=T, scene_index=np.zeros(n, np.int32), frame_index=np.arange(start, start + n, dtype=np.int32),
        **level_camera(n, 32, 24)))
    return block, images


def _rows(n: int, dropped: int = 2) -> list[store.FrameRow]:
    rows = [store.FrameRow(session=4, scene="scene_000", scene_index=0, frame_index=i, row=i,
                           stamp_ns=i * 100_000_000, log_time_ns=i * 100_000_000 + 5, rgb_encoding="jpeg",
                           rgb_width=32, rgb_height=24, frac_occupied=0.1, frac_free=0.2, frac_unknown=0.7,
                           flags=("few_points",) if i == 0 else ())
            for i in range(n)]
    rows += [store.FrameRow(session=4, scene="scene_000", scene_index=0, frame_index=n + k,
                            stamp_ns=(n + k) * 100_000_000, log_time_ns=0, rgb_encoding="jpeg",
                            drop_reason="no_sonar_in_tolerance") for k in range(dropped)]
    return rows


def write_session(session_dir: Path, sizes: list[int], fps: int = 8,
                  attrs_extra: dict | None = None) -> list[bytes]:
    """A complete session of random frames; returns the images in row order."""
    session_dir.mkdir(parents=True, exist_ok=True)
    n = sum(sizes)
    blocks, images, start = [], [], 0
    for k, size in enumerate(sizes):
        block, imgs = _block(start, size, seed=k + 1)
        blocks.append(block)
        images += imgs
        start += size
    attrs = store.make_attrs(session=4, scenes=["scene_000"], num_frames=n, cfg=CFG,
                             provenance={"inputs": [], "code_version": "test", "command": "test"},
                             extra=attrs_extra)
    writer = store.TargetsWriter(session_dir / store.ZARR_NAME, grid=CFG.grid,
                                 sector=np.ones((X, Y), bool), store_cfg=StoreConfig(frames_per_shard=fps))
    for block in blocks:
        writer.append(block)
    writer.close(attrs)
    store.write_index(session_dir / store.INDEX_NAME, _rows(n))
    (session_dir / store.SUCCESS_NAME).write_text(json.dumps({"num_frames": n}))
    return images


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[bytes]]:
    root = tmp_path_factory.mktemp("store") / "session_04"
    # Blocks that straddle shard boundaries in every way: shorter, longer, exact.
    images = write_session(root, sizes=[3, 13, 8, 1, 6])
    return root, images


def test_round_trip_matches_written_blocks(session: tuple[Path, list[bytes]]) -> None:
    root, images = session
    reader = store.TargetsReader(root)
    assert len(reader) == 31 and reader.session == 4 and reader.grid == CFG.grid
    expected = store.concat_blocks([_block(s, n, k + 1)[0] for k, (s, n) in
                                    enumerate([(0, 3), (3, 13), (16, 8), (24, 1), (25, 6)])])
    block = reader.read_block(0, len(reader))
    for name in ("grid", "observed", "visible", "stamp_ns", "T_world_ref", "frame_index", "rgb_bytes"):
        np.testing.assert_array_equal(getattr(block, name), getattr(expected, name), err_msg=name)
    assert [block.rgb(k) for k in range(len(block))] == images
    assert reader.sector.shape == (X, Y) and reader.sector.all()


def test_single_frame_reads_random_and_sequential_agree(session: tuple[Path, list[bytes]]) -> None:
    root, images = session
    reader = store.TargetsReader(root)
    block = reader.read_block(0, len(reader))
    order = [17, 3, 30, *range(len(reader))]  # random first (no cache), then sequential (cached)
    for i in order:
        grid, observed, visible = reader.targets(i)
        np.testing.assert_array_equal(grid, block.grid[i])
        np.testing.assert_array_equal(observed, block.observed[i])
        np.testing.assert_array_equal(visible, block.visible[i])
        assert reader.rgb(i) == (images[i], "jpeg")
    assert reader.image(5).shape == (24, 32, 3)


def test_read_block_unaligned_and_out_of_range(session: tuple[Path, list[bytes]]) -> None:
    reader = store.TargetsReader(session[0])
    block = reader.read_block(5, 19)
    assert len(block) == 14 and block.start == 5 and block.rgb_offsets[0] == 0
    assert block.rgb(0) == session[1][5]
    with pytest.raises(IndexError):
        reader.read_block(0, len(reader) + 1)
    with pytest.raises(IndexError):
        reader.targets(len(reader))


def test_index_has_every_frame_and_schema(session: tuple[Path, list[bytes]]) -> None:
    reader = store.TargetsReader(session[0])
    assert reader.index.num_rows == 31 and reader.index_all.num_rows == 33
    assert reader.index.column("row").to_pylist() == list(range(31))
    table = pq.read_table(session[0] / store.INDEX_NAME)  # plain pyarrow, no project code
    assert table.schema.metadata[b"format"] == b"uscenes-frames"
    assert table.column("drop_reason").to_pylist()[-1] == "no_sonar_in_tolerance"
    assert table.column("flags").to_pylist()[0] == ["few_points"]


def test_plain_zarr_opens_it(session: tuple[Path, list[bytes]]) -> None:
    group = zarr.open_group(session[0] / store.ZARR_NAME, mode="r")
    assert group.attrs["format"] == "uscenes-targets"
    assert group["grid"].shards == (8, X, Y) and group["grid"].chunks == (1, X, Y)
    assert group["rgb_offsets"].shape == (32,)


def test_version_refused_with_what_to_do(tmp_path: Path) -> None:
    write_session(tmp_path, sizes=[4])
    group = zarr.open_group(tmp_path / store.ZARR_NAME, mode="r+")
    group.attrs["format_version"] = 1  # a store of the previous version: rebuild it
    with pytest.raises(FormatError, match=r"format_version 1, this reader reads 2; rebuild"):
        store.TargetsReader(tmp_path)
    group.attrs["format"] = "something-else"
    with pytest.raises(FormatError, match="not a uscenes-tools targets store"):
        store.TargetsReader(tmp_path)


def test_schema_violation_lists_keys(tmp_path: Path) -> None:
    write_session(tmp_path, sizes=[4])
    group = zarr.open_group(tmp_path / store.ZARR_NAME, mode="r+")
    group.attrs["codes"] = {"unknown": 0, "free": 2, "occupied": 1}
    with pytest.raises(FormatError, match=r"attrs\.codes\.free"):
        store.TargetsReader(tmp_path)


def test_incomplete_session_refused(tmp_path: Path) -> None:
    write_session(tmp_path, sizes=[4])
    (tmp_path / store.SUCCESS_NAME).unlink()
    with pytest.raises(FormatError, match="incomplete session .* re-run"):
        store.TargetsReader(tmp_path)
    with pytest.raises(FormatError, match="missing does not exist"):
        store.TargetsReader(tmp_path / "missing")


def test_index_schema_problems_name_columns(tmp_path: Path) -> None:
    table = store.rows_to_table(_rows(3)).drop_columns(["pose_gap_ns"])
    table = table.set_column(0, "session", table.column("session").cast("int64"))
    problems = store.index_problems(table)
    assert "index: column 'pose_gap_ns' missing" in problems
    assert any("'session' is int64, expected int32" in p for p in problems)


def test_writer_refuses_wrong_counts(tmp_path: Path) -> None:
    block, _ = _block(0, 3, seed=1)
    attrs = store.make_attrs(session=4, scenes=["a"], num_frames=4, cfg=CFG,
                             provenance={"inputs": [], "code_version": "t", "command": "t"})
    writer = store.TargetsWriter(tmp_path / "t.zarr", grid=CFG.grid, sector=np.ones((X, Y), bool),
                                 store_cfg=StoreConfig(frames_per_shard=2))
    writer.append(block)
    with pytest.raises(FormatError, match="block starts at row 0, expected 3"):
        writer.append(block)
    with pytest.raises(FormatError, match="3 frames appended, attributes say 4"):
        writer.close(attrs)


def test_empty_store_round_trips(tmp_path: Path) -> None:
    attrs = store.make_attrs(session=4, scenes=["a"], num_frames=0, cfg=CFG,
                             provenance={"inputs": [], "code_version": "t", "command": "t"})
    writer = store.TargetsWriter(tmp_path / store.ZARR_NAME, grid=CFG.grid, sector=np.ones((X, Y), bool),
                                 store_cfg=StoreConfig())
    writer.close(attrs)
    store.write_index(tmp_path / store.INDEX_NAME, [])
    (tmp_path / store.SUCCESS_NAME).write_text("{}")
    reader = store.TargetsReader(tmp_path)
    assert len(reader) == 0 and list(reader.shard_ranges()) == []
    assert reader.read_block(0, 0).grid.shape == (0, X, Y)


def test_decode_image_raw_and_bad() -> None:
    raw = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    np.testing.assert_array_equal(store.decode_image(raw.tobytes(), "bgr8", 3, 2), raw[..., ::-1])
    assert store.decode_image(bytes(6), "mono8", 3, 2).shape == (2, 3, 3)
    with pytest.raises(FormatError, match="does not decode"):
        store.decode_image(b"\xff\xd8garbage", "jpeg")
    with pytest.raises(FormatError, match="expected 3x2x3"):
        store.decode_image(bytes(5), "rgb8", 3, 2)


def test_pipeline_schema_matches_config_dataclasses() -> None:
    """schemas/pipeline.schema.json names exactly the keys of config.py, and the bundled
    definition validates against it (so attrs.pipeline always does)."""
    import dataclasses

    import jsonschema

    from uscenes_tools.config import _SECTIONS, StaticTransformConfig, load_pipeline

    schema = load_schema("pipeline")
    top = {f.name for f in dataclasses.fields(PipelineConfig)}
    assert set(schema["properties"]) == top
    for (_, name), section in _SECTIONS.items():
        assert set(schema["properties"][name]["properties"]) == {f.name for f in dataclasses.fields(section)}, name
    statics = schema["properties"]["static_transforms"]["items"]["properties"]
    assert set(statics) == {f.name for f in dataclasses.fields(StaticTransformConfig)}
    jsonschema.validate(load_pipeline("uscenes").to_dict(), schema)


def test_writer_checks_declared_sizes(tmp_path: Path) -> None:
    block, images = _block(0, 3, seed=1)
    attrs = store.make_attrs(session=4, scenes=["a"], num_frames=3, cfg=CFG,
                             provenance={"inputs": [], "code_version": "t", "command": "t"})
    writer = store.TargetsWriter(tmp_path / "t.zarr", grid=CFG.grid, sector=np.ones((X, Y), bool),
                                 store_cfg=StoreConfig(), attrs=attrs, num_frames=3,
                                 rgb_total_bytes=sum(map(len, images)) + 1)
    writer.append(block)
    with pytest.raises(FormatError, match="declared 3 / "):
        writer.close()


def test_index_columns_from_buffers_equal_pyarrows_own_conversion() -> None:
    """``rows_to_table`` builds its columns from numpy buffers (no pandas import); the table is
    the one ``pa.table`` makes of the same Python values, nulls, empty strings and lists included."""
    import pyarrow as pa

    rows = [*_rows(5), store.FrameRow(session=4, scene="", scene_index=1, frame_index=9, stamp_ns=2**62,
                                      log_time_ns=-1, flags=("few_points", "", "clock_corrected:/x"),
                                      frac_free=0.3, drop_reason="")]
    schema = store.index_schema()
    columns = {name: [getattr(r, name) for r in rows] for name in schema.names}
    columns["flags"] = [list(r.flags) for r in rows]
    expected = pa.table(columns, schema=schema)
    table = store.rows_to_table(rows)
    table.validate(full=True)
    assert table.equals(expected)
    assert store.rows_to_table([]).equals(pa.table({n: [] for n in schema.names}, schema=schema))


def test_inline_zstd_writes_what_zarrs_zstd_writes(tmp_path: Path) -> None:
    """The writer's zstd (no thread hand-off per chunk) keeps zstd's metadata and bytes, and a
    plain zarr reads it back."""
    from zarr.codecs import Crc32cCodec, ZstdCodec

    from uscenes_tools.store.codecs import InlineZstdCodec

    values = np.random.default_rng(0).integers(0, 3, size=(8, 20, 30), dtype=np.uint8)
    for name, codec in (("ours", InlineZstdCodec(level=3)), ("zarrs", ZstdCodec(level=3))):
        root = zarr.open_group(tmp_path / f"{name}.zarr", mode="w-", zarr_format=3)
        array = root.create_array("grid", shape=values.shape, chunks=(1, 20, 30), shards=(4, 20, 30),
                                  dtype="uint8", compressors=(codec, Crc32cCodec()))
        array[...] = values
    ours, theirs = tmp_path / "ours.zarr" / "grid", tmp_path / "zarrs.zarr" / "grid"
    assert json.loads((ours / "zarr.json").read_text()) == json.loads((theirs / "zarr.json").read_text())
    shards = sorted(p.relative_to(theirs) for p in theirs.rglob("*") if p.is_file() and p.name != "zarr.json")
    assert shards and all((ours / p).read_bytes() == (theirs / p).read_bytes() for p in shards)
    assert np.array_equal(zarr.open_array(ours, mode="r")[...], values)
