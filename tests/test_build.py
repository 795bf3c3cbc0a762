"""build-targets end to end on small logs written with the project's LogWriter: the wall scene
of ``helpers.wall_scene``, whose targets must put occupied cells on the wall line and free
cells only in front of it, for every format the reader supports.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr
from helpers.wall_scene import CFG, MS, OVERRIDES, WALL_X, Faults, assert_same_arrays, write_session

from uscenes_tools import store
from uscenes_tools.build import EmptySessionError, build_session, discover_scenes
from uscenes_tools.config import load_pipeline
from uscenes_tools.errors import ConfigError, FormatError
from uscenes_tools.validate import validate_session


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("build")
    write_session(root / "raw")
    build_session(4, root / "raw", root / "out", CFG, workers=1)
    return root, root / "out" / "session_04"


def test_session_is_complete_valid_and_opens_without_project_code(built: tuple[Path, Path]) -> None:
    _, session_dir = built
    assert (session_dir / store.SUCCESS_NAME).is_file() and not (session_dir / ".parts").exists()
    report = validate_session(session_dir)
    assert report.ok, report.problems
    group = zarr.open_group(session_dir / "targets.zarr", mode="r")
    index = pq.read_table(session_dir / "frames.parquet")
    assert index.num_rows == 80  # 2 scenes x 40 RGB frames, written or dropped
    assert group["grid"].shape[0] == group.attrs["num_frames"] == (index.column("row").to_numpy() >= 0).sum()
    assert group.attrs["scenes"] == ["scene_000", "scene_001"]
    inputs = group.attrs["provenance"]["inputs"]
    assert [Path(i["path"]).name for i in inputs] == ["scene_000.mcap", "scene_001.mcap"]
    assert all(len(i["sha256"]) == 64 and i["size"] > 0 for i in inputs)


def test_frames_before_the_window_fills_and_after_poses_are_handled(built: tuple[Path, Path]) -> None:
    reader = store.TargetsReader(built[1])
    reasons = reader.index_all.column("drop_reason").to_pylist()
    # Poses run to 4.0 s, images to 3.9 s, every frame has a scan 30 ms away: nothing drops.
    assert reasons.count(None) == 80
    scans_used = reader.index.column("scans_used").to_numpy()
    assert scans_used.min() >= 4 and scans_used.max() <= CFG.accumulate.max_scans
    assert set(reader.index.column("points_after").to_pylist()) == {2048}
    residual = reader.index.column("sonar_residual_ns").to_numpy()
    assert np.all(residual == 30 * MS)


def test_targets_match_the_wall(built: tuple[Path, Path]) -> None:
    """Occupied cells on the wall line, free cells in front of it, in every frame."""
    reader = store.TargetsReader(built[1])
    g = reader.grid
    ii, jj = np.meshgrid(np.arange(g.shape[0]), np.arange(g.shape[1]), indexing="ij")
    centres = np.stack([g.x_min + (ii + 0.5) * g.resolution, g.y_min + (jj + 0.5) * g.resolution,
                        np.zeros_like(ii, float), np.ones_like(ii, float)], axis=-1)
    half_diagonal = g.resolution * np.sqrt(0.5)
    for i in range(0, len(reader), 7):
        grid, observed, visible = reader.targets(i)
        x_world = centres @ reader.T_world_ref[i][0]  # world x of every cell centre
        occupied, free = grid == 2, grid == 1
        assert occupied.sum() > 30
        assert np.all(np.abs(x_world[occupied] - WALL_X) <= half_diagonal + 1e-6)
        assert np.all(x_world[free] < WALL_X + half_diagonal)
        assert free.sum() > 10 * occupied.sum()  # the wedge in front of the wall is seen
        assert np.array_equal(observed, grid > 0)
        assert visible.any() and not np.any(visible & ~reader.sector)


def test_rerun_is_a_no_op_and_rebuild_is_identical(built: tuple[Path, Path], tmp_path: Path) -> None:
    root, session_dir = built
    again = build_session(4, root / "raw", root / "out", CFG, workers=1)
    assert again.up_to_date and again.frames_written == 80
    other = build_session(4, root / "raw", tmp_path, CFG, workers=2)  # parallel, elsewhere
    assert not other.up_to_date and other.frames_written == 80
    assert_same_arrays(session_dir, tmp_path / "session_04")


def test_parts_are_reused_across_store_settings_not_definitions(tmp_path: Path) -> None:
    from uscenes_tools.build import SceneJob, build_scene

    write_session(tmp_path / "raw", scenes=2)
    parts = tmp_path / "out" / "session_04" / ".parts"
    parts.mkdir(parents=True)
    for scene in discover_scenes(tmp_path / "raw", 4):  # what an interrupted build leaves
        build_scene(SceneJob(4, scene, CFG, parts))
    other_shards = load_pipeline("uscenes", [*OVERRIDES[:-1], "store.frames_per_shard=8"])
    summary = build_session(4, tmp_path / "raw", tmp_path / "out", other_shards, workers=1)
    assert summary.scenes_reused == 2 and summary.frames_written == 80
    assert zarr.open_group(tmp_path / "out" / "session_04" / "targets.zarr", mode="r")["grid"].shards[0] == 8
    parts.mkdir()
    build_scene(SceneJob(4, discover_scenes(tmp_path / "raw", 4)[0], CFG, parts))
    other_window = load_pipeline("uscenes", [*OVERRIDES, "time.window_after_ms=500"])
    assert build_session(4, tmp_path / "raw", tmp_path / "out", other_window, workers=1).scenes_reused == 0


def test_changed_definition_rebuilds(built: tuple[Path, Path], tmp_path: Path) -> None:
    root, _ = built
    cfg = load_pipeline("uscenes", [*OVERRIDES, "time.sonar_tolerance_ms=20"])
    with pytest.raises(EmptySessionError) as info:  # nothing written: never marked complete
        build_session(4, root / "raw", tmp_path, cfg, workers=1)
    assert info.value.summary.dropped == {"no_sonar_in_tolerance": 80}
    assert not (tmp_path / "session_04" / store.SUCCESS_NAME).exists()


@pytest.mark.parametrize("fmt", ["bag", "db3"])
def test_every_log_format_gives_the_same_targets(built: tuple[Path, Path], tmp_path: Path, fmt: str) -> None:
    write_session(tmp_path / "raw", fmt=fmt)
    build_session(4, tmp_path / "raw", tmp_path / "out", CFG, workers=1)
    assert_same_arrays(built[1], tmp_path / "out" / "session_04")


def test_injected_clock_offset_is_corrected_and_reported(tmp_path: Path) -> None:
    write_session(tmp_path / "raw", scenes=1, faults=Faults(sonar_clock_offset_ns=3_000 * MS))
    summary = build_session(4, tmp_path / "raw", tmp_path / "out", CFG, workers=1)
    assert summary.frames_written == 40 and len(summary.clock_corrections) == 1
    reader = store.TargetsReader(tmp_path / "out" / "session_04")
    sonar = next(c for c in reader.attrs["clocks"] if c["topic"] == CFG.topics.sonar)
    # True latency 40 ms, assumed 50 ms: corrected scans sit 10 ms early -> residual 20 ms.
    assert sonar["corrected"] and sonar["offset_ns"] == 3_000 * MS + 40 * MS - 50 * MS
    assert set(reader.index.column("sonar_residual_ns").to_pylist()) == {20 * MS}
    assert all(f"clock_corrected:{CFG.topics.sonar}" in f for f in reader.index.column("flags").to_pylist())


def test_unknown_session_and_missing_raw_dir(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"no raw logs for session 5: .*session_05 does not exist"):
        build_session(5, tmp_path, tmp_path / "out", CFG)
    (tmp_path / "session_05").mkdir()
    with pytest.raises(ConfigError, match="no logs"):
        discover_scenes(tmp_path, 5)


def test_reader_refuses_a_session_being_rebuilt(built: tuple[Path, Path], tmp_path: Path) -> None:
    import shutil

    copy = tmp_path / "session_04"
    shutil.copytree(built[1], copy)
    marker = json.loads((copy / store.SUCCESS_NAME).read_text())
    assert marker["num_frames"] == 80
    (copy / store.SUCCESS_NAME).unlink()
    with pytest.raises(FormatError, match="incomplete session"):
        store.TargetsReader(copy)


@pytest.mark.slow
@pytest.mark.parametrize("kill_when", ["first_part", "store_shards"])
def test_sigkill_then_rerun_equals_an_uninterrupted_build(built: tuple[Path, Path], tmp_path: Path,
                                                         kill_when: str) -> None:
    """A build killed with SIGKILL (after a scene part, or once the store being merged has
    shards) resumes to the same arrays as the uninterrupted ``built`` session, and is never
    visible as complete before."""
    import subprocess
    import sys
    import time

    root, reference = built
    out = tmp_path / "out"
    session_dir = out / "session_04"
    command = [sys.executable, "-m", "uscenes_tools.cli", "build-targets", "--session", "4",
               "--raw-root", str(root / "raw"), "--out", str(out), "--workers", "1"]
    command += [arg for item in OVERRIDES for arg in ("--set", item)]
    watch = {"first_part": lambda: any((session_dir / ".parts").glob("*.json")),
             "store_shards": lambda: (session_dir / ".targets.zarr.tmp" / "grid" / "c").exists()}[kill_when]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not watch() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.002)
    process.kill()
    assert process.wait() == -9, "the build finished before it could be killed"
    assert not (session_dir / store.SUCCESS_NAME).exists()
    with pytest.raises(FormatError):
        store.TargetsReader(session_dir)
    summary = build_session(4, root / "raw", out, CFG, workers=1)
    assert summary.scenes_reused >= 1
    assert_same_arrays(reference, session_dir)
    assert validate_session(session_dir).ok


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory):
    """One simulated scene (8 s, small images, default faults) built with the default pipeline."""
    from uscenes_tools.sim.params import SynthParams
    from uscenes_tools.sim.recording import write_recording
    from uscenes_tools.sim.scene import SceneSpec, simulate_scene

    root = tmp_path_factory.mktemp("sim")
    cfg = load_pipeline("uscenes")
    params = SynthParams(sessions=(4,), scenes_per_session=1, seconds=8.0, width=160, height=90)
    scene = simulate_scene(SceneSpec(4, 0), params, cfg)
    raw = root / "raw" / "session_04"
    raw.mkdir(parents=True)
    write_recording(scene.recording, raw / "scene_000.mcap", "mcap")
    build_session(4, root / "raw", root / "out", cfg, workers=1)
    return store.TargetsReader(root / "out" / "session_04"), scene.truth, cfg


def _structure_cells(oracle, truth, stamp_ns: int, cfg) -> np.ndarray:
    """(X, Y) bool: cells holding an exact return (true pose, every beam) on a structure."""
    from uscenes_tools.geometry import invert_transform, transform_points
    from uscenes_tools.raycast import cell_coordinates
    from uscenes_tools.sim.sonar import beam_directions, first_returns

    X, Y = cfg.grid.shape
    cells = np.zeros((X, Y), bool)
    T_ref_world = invert_transform(oracle.T_world_ref(stamp_ns))
    for T_world_sonar in truth.T_world_sonar_at(oracle.window_scans(stamp_ns, cfg)):
        t, triangle, _ = first_returns(oracle.caster, T_world_sonar, oracle.range_max)
        hit = np.isfinite(t) & (truth.triangle_structure[np.maximum(triangle, 0)] > 0)
        points = transform_points(T_ref_world @ T_world_sonar, beam_directions()[hit] * t[hit, None])
        ij = np.floor(cell_coordinates(points[:, :2], cfg.grid)).astype(int)
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < X) & (ij[:, 1] >= 0) & (ij[:, 1] < Y)
        cells[ij[inside, 0], ij[inside, 1]] = True
    return cells


def test_targets_agree_with_the_oracle(simulated) -> None:
    """Targets of a simulated scene against the simulator's oracle for the same scans.

    The oracle is the builder's definition with everything imperfect removed (true poses, all
    16,384 beams of each scan, no noise or dropouts, no subsampling); it is given the scans the
    builder used (``max_scans`` = ``scans_used``). Measured on this scene: occupied IoU
    0.53-0.58, 88-90 % of occupied cells within one cell of an oracle-occupied one (98 % before
    the strongest-echo sonar of issue 14), 5-6 % of free cells holding a true structure return. The thresholds leave room for the differences that
    are the data's, not the builder's: subsampling keeps about half of two scans' returns (a
    sparsely hit seabed ring at long range becomes free), range noise and DVL drift move returns
    by up to a cell.
    """
    from scipy.ndimage import binary_dilation

    from uscenes_tools.sim.oracle import Oracle

    reader, truth, cfg = simulated
    oracle = Oracle(truth)
    assert len(reader) >= 80  # 8 s at 12 Hz, minus the injected drops
    scans_used = reader.index.column("scans_used").to_numpy()
    for i in range(0, len(reader), 12):
        grid, _, _ = reader.targets(i)
        stamp = int(reader.stamp_ns[i])
        matched = dataclasses.replace(cfg, accumulate=dataclasses.replace(cfg.accumulate,
                                                                         max_scans=int(scans_used[i])))
        truth_bev = oracle.bev(stamp, matched)
        occupied, free = grid == 2, grid == 1
        iou = (occupied & truth_bev.occupied).sum() / (occupied | truth_bev.occupied).sum()
        near_truth = (occupied & binary_dilation(truth_bev.occupied)).sum() / occupied.sum()
        structure = _structure_cells(oracle, truth, stamp, matched)
        assert iou > 0.45, f"frame {i}: occupied IoU {iou:.3f}"
        # The simulated 3D-15 reports the strongest echo (issue 14): a side-lobe echo in front
        # of a surface puts an occupied cell in open water, as the real device does (6 % of
        # its beams lie > 0.3 m in front of their 7 x 7 median). Measured: 0.875-0.904.
        assert near_truth > 0.82, f"frame {i}: {near_truth:.3f} of occupied cells near the truth"
        assert (free & structure).sum() / free.sum() < 0.10, f"frame {i}: free cells on structures"
