"""``synthesize`` and ``uscenes-tools synth``: layout, manifest, determinism, resume, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from uscenes_tools.cli import cli
from uscenes_tools.errors import FormatError
from uscenes_tools.sim import synth as synth_module
from uscenes_tools.sim.manifest import SceneEntry, read_manifest
from uscenes_tools.sim.params import SynthParams
from uscenes_tools.sim.scene import SceneSpec
from uscenes_tools.sim.synth import synthesize, synthesize_report
from uscenes_tools.sim.truth import load_truth

from .conftest import Dataset, read_rosbags

TINY = dict(scenes_per_session=1, seconds=1.5, width=64, height=48, seed=3)


def files_of(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_and_manifest(mcap_dataset: Dataset) -> None:
    out, manifest = mcap_dataset.out, mcap_dataset.manifest
    data = json.loads((out / "manifest.json").read_text())
    assert data["format"] == "uscenes-sim-manifest" and data["version"] == 1
    assert data["params"] == mcap_dataset.params.to_dict()
    assert data["command"].startswith("uscenes-tools synth --sessions 4 --scenes-per-session 1")
    assert data["pipeline"]["topics"]["sonar"] == "/sonar_node/point_cloud"
    assert data["sessions"]["4"]["conditions"]["session"] == 4
    (entry,) = manifest.scenes
    assert entry.file == "session_04/scene_000.mcap" and (out / entry.file).is_file()
    assert entry.truth == "session_04/scene_000.truth.npz" and (out / entry.truth).is_file()
    assert (out / "session_04" / "scene_000.scene.json").is_file()
    counts = {}
    for m in read_rosbags(out / entry.file):
        counts[m.topic] = counts.get(m.topic, 0) + 1
    assert entry.messages == dict(sorted(counts.items()))
    assert entry.faults["sonar_clock_offset_ns"] == 2_500_000_000
    assert set(entry.faults["streams"]) == {"image", "camera_info", "sonar", "pose", "tf"}
    assert entry.trajectory_kind in ("transect", "orbit", "approach")
    assert read_manifest(out).to_dict() == data


@pytest.mark.parametrize("fmt", ["mcap", "db3", "bag"])
def test_same_seed_same_bytes(tmp_path: Path, fmt: str) -> None:
    params = SynthParams(sessions=(5,), fmt=fmt, **TINY)
    synthesize(tmp_path / "a", params, progress=False)
    synthesize(tmp_path / "b", params, progress=False)
    a, b = files_of(tmp_path / "a"), files_of(tmp_path / "b")
    assert list(a) == list(b) and len(a) >= 4
    for name in a:
        assert a[name] == b[name], name


def test_another_seed_gives_another_scene(tmp_path: Path) -> None:
    synthesize(tmp_path / "a", SynthParams(sessions=(5,), **TINY), progress=False)
    synthesize(tmp_path / "b", SynthParams(sessions=(5,), **{**TINY, "seed": 4}), progress=False)
    truth_a = load_truth(tmp_path / "a" / "session_05" / "scene_000.truth.npz")
    truth_b = load_truth(tmp_path / "b" / "session_05" / "scene_000.truth.npz")
    assert truth_a.vertices.shape != truth_b.vertices.shape or \
        not np.array_equal(truth_a.vertices, truth_b.vertices)


def test_scene_output_does_not_depend_on_the_other_scenes(tmp_path: Path) -> None:
    """Per-scene seeds come from (seed, session, scene): scheduling and set do not matter."""
    synthesize(tmp_path / "one", SynthParams(sessions=(3,), **TINY), progress=False)
    synthesize(tmp_path / "two", SynthParams(sessions=(2, 3), **TINY), progress=False)
    name = "session_03/scene_000.mcap"
    assert files_of(tmp_path / "one")[name] == files_of(tmp_path / "two")[name]


def test_workers_give_the_same_bytes(tmp_path: Path) -> None:
    params = SynthParams(sessions=(2, 6), **TINY)
    synthesize(tmp_path / "serial", params, progress=False)
    synthesize(tmp_path / "pool", params, progress=False, workers=2)
    assert files_of(tmp_path / "serial") == files_of(tmp_path / "pool")


def test_rerun_skips_complete_scenes(tmp_path: Path) -> None:
    params = SynthParams(sessions=(7,), **TINY)
    first = synthesize_report(tmp_path, params, progress=False)
    before = files_of(tmp_path)
    mtimes = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*.mcap")}
    second = synthesize_report(tmp_path, params, progress=False)
    assert (first.simulated, first.skipped) == (1, 0)
    assert (second.simulated, second.skipped) == (0, 1)
    assert files_of(tmp_path) == before
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*.mcap")} == mtimes
    third = synthesize_report(tmp_path, SynthParams(sessions=(7,), **{**TINY, "seed": 9}),
                              progress=False)
    assert third.simulated == 1  # other parameters: the scene is made again


def test_interrupted_run_leaves_no_manifest(tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    params = SynthParams(sessions=(2, 3), **TINY)
    real_run_scene = synth_module.run_scene

    def failing(out: Path, spec: SceneSpec, params: SynthParams, on_frame=None) -> SceneEntry:
        if spec.session == 3:
            raise KeyboardInterrupt
        return real_run_scene(out, spec, params, on_frame)

    monkeypatch.setattr(synth_module, "run_scene", failing)
    with pytest.raises(KeyboardInterrupt):
        synthesize(tmp_path, params, progress=False)
    assert not (tmp_path / "manifest.json").exists()
    with pytest.raises(FormatError, match="not a complete synthesised dataset"):
        read_manifest(tmp_path)
    monkeypatch.setattr(synth_module, "run_scene", real_run_scene)
    report = synthesize_report(tmp_path, params, progress=False)
    assert (report.simulated, report.skipped) == (1, 1)
    assert len(read_manifest(tmp_path).scenes) == 2


def test_cli_writes_a_dataset(tmp_path: Path) -> None:
    result = CliRunner().invoke(cli, [
        "synth", "--out", str(tmp_path), "--sessions", "4", "--scenes-per-session", "1",
        "--seconds", "1", "--width", "64", "--height", "48", "--format", "bag", "--organized",
        "--intensity", "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "frames/s" in result.output
    (entry,) = read_manifest(tmp_path).scenes
    assert entry.file.endswith(".bag") and (tmp_path / entry.file).is_file()
    clouds = [m.msg for m in read_rosbags(tmp_path / entry.file)
              if m.topic == "/sonar_node/point_cloud"]
    cloud = clouds[0]
    assert (cloud.height, cloud.width, cloud.is_dense) == (64, 256, False)
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "intensity"]
    values = np.frombuffer(bytes(cloud.data), np.float32).reshape(64, 256, cloud.point_step // 4)
    assert 0 < np.isnan(values[..., 0]).sum() < 64 * 256


@pytest.mark.parametrize("args, message", [
    (["--sessions", "9"], "unknown session 9"),
    (["--sessions", "1"], "unknown session 1"),
    (["--sessions", "2,x"], "expected a number"),
    (["--seconds", "-1"], "must be > 0"),
    (["--seconds", "0"], "must be > 0"),
    (["--seconds", "0.1"], "too short"),
    (["--format", "zip"], "'zip' is not one of"),
    (["--camera-hz", "30"], "not in the range 10.0<=x<=15.0"),
    (["--pipeline", "nonesuch"], "unknown pipeline 'nonesuch'"),
])
def test_cli_rejects_bad_arguments(tmp_path: Path, args: list[str], message: str) -> None:
    result = CliRunner().invoke(cli, ["synth", "--out", str(tmp_path / "out"), *args])
    assert result.exit_code == 2
    assert message in result.output
    assert not (tmp_path / "out" / "manifest.json").exists()


def test_cli_rejects_an_unwritable_out_dir(tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    result = CliRunner().invoke(cli, ["synth", "--out", str(blocker / "sub")])
    assert result.exit_code == 2
    assert "--out" in result.output and "not writable" in result.output
