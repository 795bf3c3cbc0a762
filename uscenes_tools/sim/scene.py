"""Simulate one scene: world, trajectory, sensors, clocks -> ``SceneRecording`` + ``SceneTruth``.

Randomness: every scene draws from its own ``numpy.random.SeedSequence(seed, spawn_key=
(session, scene))``, split into one generator per component, so a scene's bytes depend on
(seed, session, scene, parameters) only, never on which other scenes run or in which order.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from ..config import PipelineConfig
from ..geometry import split_transform, split_transforms
from ..records import ImageFrame, PoseSample, SonarScan, Transform
from . import dvl, faults, sonar
from .camera import PinholeCamera
from .caster import MeshCaster
from .layout import SceneLayout, plan_layout
from .noise import make_lattice
from .params import SIM_MODEL_VERSION, SynthParams
from .recording import LogMessage, SceneRecording
from .render import Renderer
from .trajectory import TRAJECTORY_KINDS, Trajectory, follow_terrain, plan_path
from .truth import SceneTruth, timing_arrays
from .water import SessionConditions, conditions_for
from .world import WorldMesh, build_world, draw_seabed

log = logging.getLogger(__name__)

CAMERA_LINK = "camera_link"
SESSION_EPOCH_NS = 1_716_192_000 * faults.NS  # 2024-05-20T08:00:00Z, the first dive
SESSION_SPACING_NS = 3 * 86_400 * faults.NS  # a dive every three days
SCENE_GAP_NS = 300 * faults.NS  # between the end of one scene and the next
TRUTH_RATE_HZ = 100.0
COMPONENTS = ("layout", "world", "trajectory", "timing", "dvl", "sonar", "camera")
FOOTPRINT = np.array([[0, 0], [0.5, 0], [-0.5, 0], [0, 0.4], [0, -0.4]])  # m, vehicle outline


@dataclass(frozen=True)
class SceneSpec:
    session: int
    index: int  # scene number within the session, from 0

    @property
    def name(self) -> str:
        return f"scene_{self.index:03d}"

    @property
    def trajectory_kind(self) -> str:
        """Kinds cycle over scenes (shifted per session) so every session gets all of them."""
        return TRAJECTORY_KINDS[(self.index + self.session) % len(TRAJECTORY_KINDS)]


@dataclass(frozen=True)
class SimulatedScene:
    recording: SceneRecording
    truth: SceneTruth
    frames: int  # camera frames generated (dropped ones included)


def scene_rngs(seed: int, spec: SceneSpec) -> dict[str, np.random.Generator]:
    """One generator per component, derived from (seed, session, scene) only."""
    root = np.random.SeedSequence(seed, spawn_key=(spec.session, spec.index))
    return {name: np.random.default_rng(child)
            for name, child in zip(COMPONENTS, root.spawn(len(COMPONENTS)), strict=True)}


def scene_start_ns(spec: SceneSpec, seconds: float, rng: np.random.Generator) -> int:
    session_start = SESSION_EPOCH_NS + (spec.session - 2) * SESSION_SPACING_NS
    slot = round(seconds * faults.NS) + SCENE_GAP_NS
    return session_start + spec.index * slot + int(rng.integers(0, 60 * faults.NS))


@dataclass(frozen=True)
class _Scene:
    """The simulated world of one scene before any sensor message is made."""

    conditions: SessionConditions
    layout: SceneLayout
    world: WorldMesh
    caster: MeshCaster
    timing: faults.SceneTiming
    trajectory: Trajectory
    dvl_errors: dvl.DvlErrors
    published: np.ndarray  # (P, 4, 4) T_odom_base at the pose stamps
    camera: PinholeCamera


def simulate_scene(spec: SceneSpec, params: SynthParams, cfg: PipelineConfig,
                   on_frame: Callable[[int], None] | None = None) -> SimulatedScene:
    """Everything of one scene, in memory. ``on_frame(n)`` reports camera frames as done."""
    rngs = scene_rngs(params.seed, spec)
    scene = _build(spec, params, rngs)
    recording = _record(spec, scene, params, cfg, rngs, on_frame)
    truth = SceneTruth(_truth_meta(spec, params, scene), _truth_arrays(scene, params))
    return SimulatedScene(recording, truth, int(scene.timing.streams["image"].true_ns.size))


def _build(spec: SceneSpec, params: SynthParams, rngs: dict[str, np.random.Generator]) -> _Scene:
    """World, schedules and faults, true and published trajectory."""
    conditions = conditions_for(spec.session)
    plan = plan_path(spec.trajectory_kind, rngs["layout"], params.seconds)
    layout = plan_layout(plan, rngs["layout"], params.seconds)
    lattice = make_lattice(rngs["world"])
    world = build_world(layout, draw_seabed(rngs["world"], layout, lattice), conditions,
                        rngs["world"])
    caster = MeshCaster(world.vertices, world.triangles)
    start = scene_start_ns(spec, params.seconds, rngs["timing"])
    timing = faults.scene_timing(rngs["timing"], start, params.seconds, params.camera_hz,
                                 params.pose_hz, params.faults,
                                 round(params.sonar_clock_offset_s * faults.NS))
    trajectory = follow_terrain(plan, _footprint_height(caster), rngs["trajectory"], start)
    errors = dvl.draw_errors(rngs["dvl"])
    published = dvl.dead_reckoning(trajectory, timing.streams["pose"].true_ns, errors, rngs["dvl"])
    camera = PinholeCamera.from_rig(params.rig, params.width, params.height)
    return _Scene(conditions, layout, world, caster, timing, trajectory, errors, published, camera)


def _record(spec: SceneSpec, scene: _Scene, params: SynthParams, cfg: PipelineConfig,
            rngs: dict[str, np.random.Generator],
            on_frame: Callable[[int], None] | None) -> SceneRecording:
    """All messages of the scene, as the recorder would have written them."""
    renderer = Renderer(scene.world, scene.caster, scene.camera, scene.conditions,
                        params.rig.T_base_optical(), rngs["camera"], params.jpeg_quality)
    streams = scene.timing.streams
    messages = [_tf_static(params, cfg, scene.timing.start_ns)]
    messages += _images(renderer, scene.trajectory, scene.timing, cfg, on_frame)
    messages += _camera_infos(scene.camera, streams["camera_info"], cfg)
    messages += _scans(scene.caster, scene.world, scene.trajectory, streams["sonar"], params,
                       cfg, rngs["sonar"])
    messages += _poses(scene.published, streams["tf"], cfg, "tf")
    if cfg.topics.pose_type != "tf":  # else the rig publishes its pose on /tf only
        messages += _poses(scene.published, streams["pose"], cfg, "pose")
    return SceneRecording.from_messages(spec.session, spec.name, messages, cfg.topics.pose_type)


def _footprint_height(caster: MeshCaster) -> Callable[[np.ndarray], np.ndarray]:
    """(K, 2) path -> (K,) highest surface under the vehicle's outline."""
    def height(xy: np.ndarray) -> np.ndarray:
        probes = (xy[:, None, :] + FOOTPRINT[None]).reshape(-1, 2)
        return caster.highest_surface(probes).reshape(xy.shape[0], -1).max(axis=1)
    return height


def _copies(stream: faults.StreamTiming) -> Iterator[tuple[int, int]]:
    """(index, log time) of every recorded copy: kept messages once, duplicated ones twice."""
    second = dict(zip(stream.duplicated.tolist(), stream.duplicate_log_ns.tolist(), strict=True))
    for index in np.flatnonzero(stream.kept).tolist():
        yield index, int(stream.log_ns[index])
        if index in second:
            yield index, second[index]


def _tf_static(params: SynthParams, cfg: PipelineConfig, start: int) -> LogMessage:
    rig, frames = params.rig, cfg.frames
    # Static transforms carry the time they were published, as robot_state_publisher does.
    transforms = tuple(
        Transform(start, parent, child, *split_transform(T)) for parent, child, T in (
            (frames.base, frames.sonar, rig.T_base_sonar()),
            (frames.base, CAMERA_LINK, rig.T_base_camera_link()),
            (CAMERA_LINK, frames.camera, rig.T_camera_link_optical())))
    return LogMessage(start, "tf_static", cfg.topics.tf_static, 0, transforms)


def _images(renderer: Renderer, trajectory: Trajectory, timing: faults.SceneTiming,
            cfg: PipelineConfig, on_frame: Callable[[int], None] | None) -> list[LogMessage]:
    stream = timing.streams["image"]
    poses = trajectory.poses_at(stream.true_ns)
    kept = stream.kept
    encoded: dict[int, bytes] = {}
    for index in range(stream.true_ns.size):
        if kept[index]:  # a dropped frame is never rendered
            time_s = (int(stream.true_ns[index]) - timing.start_ns) * 1e-9
            encoded[index] = renderer.encode(renderer.render(poses[index], time_s, index))
        if on_frame is not None:
            on_frame(1)
    camera = renderer.camera
    return [LogMessage(log_ns, "image", cfg.topics.image, index, ImageFrame(
        stamp_ns=int(stream.header_ns[index]), log_time_ns=log_ns, frame_id=cfg.frames.camera,
        encoding="jpeg", data=encoded[index], width=camera.width, height=camera.height,
        topic=cfg.topics.image)) for index, log_ns in _copies(stream)]


def _camera_infos(camera: PinholeCamera, stream: faults.StreamTiming,
                  cfg: PipelineConfig) -> list[LogMessage]:
    return [LogMessage(log_ns, "camera_info", cfg.topics.camera_info, index,
                       camera.camera_info(int(stream.header_ns[index]), cfg.frames.camera))
            for index, log_ns in _copies(stream)]


def _scans(caster: MeshCaster, world: WorldMesh, trajectory: Trajectory,
           stream: faults.StreamTiming, params: SynthParams, cfg: PipelineConfig,
           rng: np.random.Generator) -> list[LogMessage]:
    model = sonar.SonarModel()
    T_world_sonar = trajectory.poses_at(stream.true_ns) @ params.rig.T_base_sonar()
    pings = {index: sonar.simulate_ping(caster, T_world_sonar[index], world.reflectivity,
                                        world.triangle_structure, model, rng)
             for index in np.flatnonzero(stream.kept).tolist()}
    out = []
    for index, log_ns in _copies(stream):
        ping = pings[index]
        points, beams = sonar.ping_points(ping)
        intensity = None
        if params.intensity:
            intensity = sonar.intensity_of(ping.strength_db.reshape(-1)[beams], model)
        scan = SonarScan(stamp_ns=int(stream.header_ns[index]), log_time_ns=log_ns,
                         frame_id=cfg.frames.sonar, points=points, intensity=intensity,
                         beams_total=sonar.BEAMS_H * sonar.BEAMS_V, topic=cfg.topics.sonar)
        organized = sonar.organized_points(ping) if params.organized else None
        out.append(LogMessage(log_ns, "sonar", cfg.topics.sonar, index, scan, organized))
    return out


def _poses(published: np.ndarray, stream: faults.StreamTiming, cfg: PipelineConfig,
           kind: str) -> list[LogMessage]:
    """Odometry (``kind`` pose) or /tf odom -> base_link (``kind`` tf) of the published pose."""
    frames, out = cfg.frames, []
    topic = cfg.topics.pose if kind == "pose" else cfg.topics.tf
    translations, rotations = split_transforms(published)
    for index, log_ns in _copies(stream):
        translation, rotation = translations[index], rotations[index]
        stamp = int(stream.header_ns[index])
        if kind == "pose":
            record = PoseSample(stamp, log_ns, frames.world, frames.base, translation, rotation)
        else:
            record = (Transform(stamp, frames.world, frames.base, translation, rotation),)
        out.append(LogMessage(log_ns, kind, topic, index, record))
    return out


def _truth_arrays(scene: _Scene, params: SynthParams) -> dict[str, np.ndarray]:
    timing, world, rig = scene.timing, scene.world, params.rig
    grid = np.arange(timing.start_ns - faults.NS, timing.end_ns + faults.NS,
                     round(faults.NS / TRUTH_RATE_HZ), dtype=np.int64)
    sensor = [s.true_ns for s in timing.streams.values()]
    stamps = np.unique(np.concatenate([grid, *sensor]))
    return {
        "mesh/vertices": world.vertices, "mesh/triangles": world.triangles,
        "mesh/triangle_structure": world.triangle_structure, "mesh/materials": world.materials,
        "trajectory/stamps_ns": stamps,
        "trajectory/T_world_base": scene.trajectory.poses_at(stamps),
        "published/stamps_ns": timing.streams["pose"].true_ns.astype(np.int64),
        "published/T_odom_base": scene.published,
        "extrinsics/T_base_sonar": rig.T_base_sonar(),
        "extrinsics/T_base_camera_link": rig.T_base_camera_link(),
        "extrinsics/T_camera_link_optical": rig.T_camera_link_optical(),
        "camera/K": scene.camera.K, "camera/D": scene.camera.D,
        **timing_arrays(timing.streams),
    }


def _truth_meta(spec: SceneSpec, params: SynthParams, scene: _Scene) -> dict:
    return {
        "session": spec.session, "scene": spec.name, "seed": params.seed,
        "model_version": SIM_MODEL_VERSION,
        "scene_digest": params.scene_digest(spec.session, spec.index),
        "trajectory_kind": spec.trajectory_kind, "focus": scene.layout.focus,
        "start_ns": scene.timing.start_ns, "end_ns": scene.timing.end_ns,
        "structures": [{"id": 0, "kind": "seabed"}]
                      + [s.to_dict() for s in scene.layout.structures],
        "conditions": scene.conditions.to_dict(), "sonar_model": sonar.SonarModel().to_dict(),
        "sonar": {"beams_h": sonar.BEAMS_H, "beams_v": sonar.BEAMS_V,
                  "fov_h_deg": sonar.FOV_H_DEG, "fov_v_deg": sonar.FOV_V_DEG,
                  "range_min": sonar.RANGE_MIN, "pixel_scale": sonar.PIXEL_SCALE},
        "camera": {"width": params.width, "height": params.height, "hz": params.camera_hz},
        "dvl_errors": scene.dvl_errors.to_dict(), "faults": scene.timing.summary(),
        "frames": {"camera_link": CAMERA_LINK}, "triangles": int(scene.world.triangles.shape[0]),
    }
