"""One definition of the targets format (``uscenes_tools/targets_format.py``): the docs, the
schema and the written store agree with it; the stored camera geometry projects the targets
into their images; xarray opens a store as a labelled dataset."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import zarr
from helpers import wall_scene
from helpers.wall_scene import CFG, write_session

from uscenes_tools import targets_format as fmt
from uscenes_tools.build import build_session, producers
from uscenes_tools.masks import cell_centres
from uscenes_tools.store import ZARR_NAME, TargetsReader
from uscenes_tools.validate import validate_session

REPO = Path(__file__).resolve().parents[1]


# A camera narrower than the sonar (56 deg against 90 deg), so that the wall has occupied cells
# both inside and outside the visible wedge.
NARROW = dataclasses.replace(wall_scene.CAMERA, K=np.array([[60.0, 0, 32], [0, 60, 18], [0, 0, 1]]))


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("format")
    wide, wall_scene.CAMERA = wall_scene.CAMERA, NARROW
    try:
        write_session(root / "raw", scenes=1)
    finally:
        wall_scene.CAMERA = wide
    return build_session(4, root / "raw", root / "targets", CFG).out_dir


def test_docs_hold_the_array_table() -> None:
    docs = (REPO / "docs" / "targets_format.md").read_text()
    assert fmt.markdown_table() in docs, "regenerate it: python -m uscenes_tools.targets_format"
    assert f"format_version {fmt.FORMAT_VERSION})" in docs.splitlines()[0]


def test_schema_agrees_with_the_format() -> None:
    schema = json.loads((REPO / "schemas" / "targets.schema.json").read_text())
    assert schema["properties"]["format"]["const"] == fmt.FORMAT_NAME
    assert schema["properties"]["format_version"]["const"] == fmt.FORMAT_VERSION
    codes = schema["properties"]["codes"]["properties"]
    assert {name: spec["const"] for name, spec in codes.items()} == fmt.CODES


def test_every_array_is_written_as_the_table_says(built: Path) -> None:
    root = zarr.open_group(built / ZARR_NAME, mode="r")
    assert sorted(name for name, _ in root.arrays()) == sorted(fmt.ARRAY_NAMES)
    for spec in fmt.ARRAYS:
        array = root[spec.name]
        assert tuple(array.metadata.dimension_names) == spec.dims, spec.name
        assert str(array.dtype) == spec.dtype, spec.name
    assert validate_session(built).ok


def test_xarray_opens_a_store_as_a_labelled_dataset(built: Path) -> None:
    import xarray as xr  # a dev dependency: users of gridded data reach for it first
    ds = xr.open_zarr(built / ZARR_NAME, consolidated=False)
    assert ds["grid"].dims == ("frame", "x", "y")
    assert ds.sizes["x"] == CFG.grid.shape[0] and ds.sizes["y"] == CFG.grid.shape[1]
    x, y = cell_centres(CFG.grid)
    np.testing.assert_allclose(ds["x"].values, x[:, 0])
    np.testing.assert_allclose(ds["y"].values, y[0, :])
    assert "stamp_ns" in ds["grid"].coords and ds["camera_K"].dims == ("frame", "k_row", "k_col")
    # labelled selection: the cell 2 m ahead on the axis, by metres
    reader = TargetsReader(built)
    cell = ds["grid"].isel(frame=3).sel(x=2.0, y=0.0, method="nearest")
    i, j = int(np.argmin(np.abs(x[:, 0] - 2.0))), int(np.argmin(np.abs(y[0, :])))
    assert int(cell) == int(reader.targets(3)[0][i, j])


def test_occupied_cells_project_into_the_image_where_visible(built: Path) -> None:
    """Each frame's occupied cells, at the camera's height, projected with cv2.projectPoints
    through the stored K and T_ref_camera: their horizontal image coordinate lies inside the
    image exactly where the visible mask is true (the rig's camera is level; cells within a
    pixel of the image edge aside)."""
    reader = TargetsReader(built)
    x, y = cell_centres(reader.grid)
    checked = outside = 0
    for i in range(len(reader)):
        grid, _, visible = reader.targets(i)
        camera = reader.camera(i)
        occupied = grid == fmt.OCCUPIED
        T_camera_ref = np.linalg.inv(camera.T_ref_camera)
        points = np.stack([x[occupied], y[occupied], np.full(occupied.sum(), camera.T_ref_camera[2, 3])], 1)
        rvec, _ = cv2.Rodrigues(T_camera_ref[:3, :3])
        pixels, _ = cv2.projectPoints(points, rvec, T_camera_ref[:3, 3], camera.K, camera.D[:5])
        u = pixels[:, 0, 0]
        in_front = (points - camera.T_ref_camera[:3, 3]) @ camera.T_ref_camera[:3, 2] > 0
        inside = in_front & (u >= 0) & (u <= camera.width)
        clear = np.abs(u) > 1.0
        clear &= np.abs(u - camera.width) > 1.0
        assert np.array_equal(inside[clear], visible[occupied][clear]), f"frame {i}"
        checked += int(clear.sum())
        outside += int((clear & ~inside).sum())
    assert checked > 100 and 0.1 * checked < outside < 0.9 * checked  # both sides are tested


def test_validate_checks_the_stored_geometry(built: Path, tmp_path: Path) -> None:
    session = tmp_path / built.name
    shutil.copytree(built, session)
    root = zarr.open_group(session / ZARR_NAME, mode="r+")
    K, T = root["camera_K"][...], root["T_ref_camera"][...]
    K[2, 0, 0] = -1.0  # a negative focal length
    K[4, 0, 0] *= 2.0  # another camera than the one the visible mask was made with
    T[3, 0, 0] = 2.0  # not a rotation
    root["camera_K"][...], root["T_ref_camera"][...] = K, T
    problems = validate_session(session).problems
    assert any(p.startswith("cameras: frame 2: focal lengths") for p in problems)
    assert any(p.startswith("cameras: frame 3: T_ref_camera is not a rigid transform") for p in problems)
    assert any(p.startswith("cameras: frame 4: visible differs in") for p in problems)


def test_a_new_array_is_an_entry_in_the_table_and_its_producer(tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """Nothing but ``ARRAYS`` and the build's ``PRODUCERS`` changes: the build collects and
    writes the new arrays, ``TargetsReader`` reads them back (a grid one on demand, a small one
    at open), ``validate`` checks them (a deleted shard of one is damage)."""
    hits = fmt.ArraySpec(name="dummy_hits", dtype="int16", dims=("frame", "x", "y"), layout="grid",
                         meaning="occupied cells, weighted by the frame index")
    index = fmt.ArraySpec(name="dummy_index", dtype="int32", dims=("frame",), layout="frame",
                          meaning="frame index, doubled")
    monkeypatch.setattr(fmt, "ARRAYS", (*fmt.ARRAYS, hits, index))
    monkeypatch.setitem(producers.PRODUCERS, "dummy_hits",
                        lambda frame: (frame.grid == fmt.OCCUPIED) * frame.aligned.frame_index)
    monkeypatch.setitem(producers.PRODUCERS, "dummy_index", lambda frame: 2 * frame.aligned.frame_index)
    write_session(tmp_path / "raw", scenes=1, seconds=2.0)
    out = build_session(4, tmp_path / "raw", tmp_path / "targets", CFG, workers=1).out_dir

    reader = TargetsReader(out)
    block = reader.read_block(0, len(reader))
    assert len(reader) > 5 and block.dummy_hits.dtype == np.int16 and block.dummy_hits.any()
    np.testing.assert_array_equal(block.dummy_hits, (block.grid == fmt.OCCUPIED) * block.frame_index[:, None, None])
    np.testing.assert_array_equal(reader.dummy_index, 2 * reader.frame_index)
    assert validate_session(out).ok

    (out / ZARR_NAME / "dummy_hits" / "c" / "0" / "0" / "0").unlink()
    assert any(p.startswith("arrays: ") and "array 'dummy_hits': shard file" in p
               for p in validate_session(out).problems)
