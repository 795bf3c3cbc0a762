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
from ..geometry import split_transform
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


def simulate_scene(spec: SceneSpec, params: SynthParams, cfg: PipelineConfig,
                   on_frame: Callable[[int], None] | None = None) -> SimulatedScene:
    """Everything of one scene, in memory. ``on_frame(n)`` reports camera frames as done."""
    rngs = scene_rngs(params.seed, spec)
    conditions = conditions_for(spec.session)
    plan = plan_path(spec.trajectory_kind, rngs["layout"], params.seconds)
    layout = plan_layout(plan, rngs["layout"], params.seconds)
    lattice = make_lattice(rngs["world"])
    world = build_world(layout, draw_seabed(rngs["world"], layout, lattice), conditions,
                        rngs["world"])
    caster = MeshCaster(world.vertices, world.triangles)
    start = scene_start_ns(spec, params.seconds, rngs["timing"])
    offset = round(params.sonar_clock_offset_s * faults.NS)
    timing = faults.scene_timing(rngs["timing"], start, params.seconds, params.camera_hz,
                                 params.pose_hz, params.faults, offset)
    trajectory = follow_terrain(plan, _footprint_height(caster), rngs["trajectory"], start)
    errors = dvl.draw_errors(rngs["dvl"])
    pose_stamps = timing.streams["pose"].true_ns
    published = dvl.dead_reckoning(trajectory, pose_stamps, errors, rngs["dvl"])
    camera = PinholeCamera.from_rig(params.rig, params.width, params.height)
    renderer = Renderer(world, caster, camera, conditions, params.rig.T_base_optical(),
                        rngs["camera"], params.jpeg_quality)
    messages = [_tf_static(params, cfg, start)]
    messages += _images(renderer, trajectory, timing, cfg, on_frame)
    messages += _camera_infos(camera, timing.streams["camera_info"], cfg)
    messages += _scans(caster, world, trajectory, timing.streams["sonar"], params, cfg,
                       rngs["sonar"])
    messages += _poses(published, timing.streams["pose"], cfg, "pose")
    messages += _poses(published, timing.streams["tf"], cfg, "tf")
    pose_msgtype = cfg.topics.pose_type
    if pose_msgtype == "tf":  # the rig publishes its pose on /tf only
        messages = [m for m in messages if m.kind != "pose"]
    recording = SceneRecording.from_messages(spec.session, spec.name, messages, pose_msgtype)
    meta = _truth_meta(spec, params, layout, conditions, errors, timing, world)
    truth = SceneTruth(meta, _truth_arrays(world, trajectory, timing, pose_stamps, published,
                                           params, camera))
    return SimulatedScene(recording, truth, int(timing.streams["image"].true_ns.size))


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
            intensity = sonar.intensity_of(ping.strength_db.reshape(-1)[beams])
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
    for index, log_ns in _copies(stream):
        translation, rotation = split_transform(published[index])
        stamp = int(stream.header_ns[index])
        if kind == "pose":
            record = PoseSample(stamp, log_ns, frames.world, frames.base, translation, rotation)
        else:
            record = (Transform(stamp, frames.world, frames.base, translation, rotation),)
        out.append(LogMessage(log_ns, kind, topic, index, record))
    return out


def _truth_arrays(world: WorldMesh, trajectory: Trajectory, timing: faults.SceneTiming,
                  pose_stamps: np.ndarray, published: np.ndarray, params: SynthParams,
                  camera: PinholeCamera) -> dict[str, np.ndarray]:
    grid = np.arange(timing.start_ns - faults.NS, timing.end_ns + faults.NS,
                     round(faults.NS / TRUTH_RATE_HZ), dtype=np.int64)
    sensor = [s.true_ns for s in timing.streams.values()]
    stamps = np.unique(np.concatenate([grid, *sensor]))
    rig = params.rig
    return {
        "mesh/vertices": world.vertices, "mesh/triangles": world.triangles,
        "mesh/triangle_structure": world.triangle_structure, "mesh/materials": world.materials,
        "trajectory/stamps_ns": stamps, "trajectory/T_world_base": trajectory.poses_at(stamps),
        "published/stamps_ns": pose_stamps.astype(np.int64), "published/T_odom_base": published,
        "extrinsics/T_base_sonar": rig.T_base_sonar(),
        "extrinsics/T_base_camera_link": rig.T_base_camera_link(),
        "extrinsics/T_camera_link_optical": rig.T_camera_link_optical(),
        "camera/K": camera.K, "camera/D": camera.D,
        **timing_arrays(timing.streams),
    }


def _truth_meta(spec: SceneSpec, params: SynthParams, layout: SceneLayout,
                conditions: SessionConditions, errors: dvl.DvlErrors, timing: faults.SceneTiming,
                world: WorldMesh) -> dict:
    return {
        "session": spec.session, "scene": spec.name, "seed": params.seed,
        "model_version": SIM_MODEL_VERSION, "scene_digest": params.scene_digest(spec.session, spec.index),
        "trajectory_kind": spec.trajectory_kind, "focus": layout.focus,
        "start_ns": timing.start_ns, "end_ns": timing.end_ns,
        "structures": [{"id": 0, "kind": "seabed"}] + [s.to_dict() for s in layout.structures],
        "conditions": conditions.to_dict(), "sonar_model": sonar.SonarModel().to_dict(),
        "sonar": {"beams_h": sonar.BEAMS_H, "beams_v": sonar.BEAMS_V,
                  "fov_h_deg": sonar.FOV_H_DEG, "fov_v_deg": sonar.FOV_V_DEG,
                  "range_min": sonar.RANGE_MIN, "pixel_scale": sonar.PIXEL_SCALE},
        "camera": {"width": params.width, "height": params.height, "hz": params.camera_hz},
        "dvl_errors": errors.to_dict(), "faults": timing.summary(),
        "frames": {"camera_link": CAMERA_LINK}, "triangles": int(world.triangles.shape[0]),
    }
