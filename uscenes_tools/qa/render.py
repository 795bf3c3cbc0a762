"""``uscenes-tools render``: the gallery picture of one frame, and the re-accumulation behind it.

The shards keep the targets, not the points they were ray cast from. To project the points
into the image, the frame's scene is read again with the pipeline's own reader and aligner,
and the frame's window is accumulated again with the build's seed (``frame_seed``), which
gives the very points the build used. The image is the stored one (what training sees).
"""

from __future__ import annotations

import html
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import click
import numpy as np

from ..align import AlignedFrame, SceneAlignment, align_scene
from ..config import PipelineConfig
from ..errors import ConfigError, StageError, format_stamp
from ..frame_recipe import frame_cloud
from ..geometry import invert_transform
from ..records import CameraInfo, Transform
from ..rosio import read_streams
from ..sessions import DEFAULT_TARGETS_ROOT, parse_sessions, session_dirname
from ..store import FrameRow, TargetsReader, decode_image, session_pipeline
from .findings import FrameRef, frame_anchor
from .gallery import Projection, grid_lines, project_points, render_frame
from .inputs import SceneLog, scene_logs

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SceneReplay:
    """A scene re-read and re-aligned as the build did it."""

    scene: str
    alignment: SceneAlignment
    camera_info: CameraInfo | None
    session: int
    static_transforms: tuple[Transform, ...]  # the log's /tf_static, completed by the definition

    def frame(self, frame_index: int, stamp_ns: int) -> AlignedFrame:
        """The aligned frame with this index; checks its stamp against the index's."""
        frames = self.alignment.frames
        if not 0 <= frame_index < len(frames) or frames[frame_index].stamp_ns != stamp_ns:
            raise StageError(
                f"scene {self.scene} frame {frame_index} (t={format_stamp(stamp_ns)}): the raw log "
                "does not give this frame any more; was it changed since the targets were built?")
        return frames[frame_index]

    def points_ref(self, frame: AlignedFrame, cfg: PipelineConfig) -> np.ndarray | None:
        """(N, 3) float32 accumulated points of an aligned frame in its reference frame."""
        cloud = frame_cloud(self.alignment, frame, cfg, self.session, self.scene) if frame.scan_indices else None
        return None if cloud is None else np.asarray(cloud.points, dtype=np.float32)

    def T_camera_ref(self) -> np.ndarray | None:
        ex = self.alignment.extrinsics
        if ex.T_base_sonar is None or ex.T_base_camera is None:
            return None
        return invert_transform(ex.T_ref_camera())


def replay_scene(scene_log: SceneLog, cfg: PipelineConfig, session: int) -> SceneReplay:
    """Read and align one scene with the pipeline's reader and aligner."""
    streams = read_streams(scene_log.path, cfg)
    info = streams.camera_info
    alignment = align_scene(streams.images, streams.scans, streams.poses, streams.static_transforms,
                            info, cfg)
    return SceneReplay(scene_log.scene, alignment, info, session, tuple(streams.static_transforms))


def frame_row(reader: TargetsReader, scene: str, frame_index: int) -> FrameRow:
    """The index row of (scene, frame); ``ConfigError`` naming what exists if absent."""
    table = reader.index_all
    scenes = np.asarray(table.column("scene").to_pylist(), dtype=object)
    frames = table.column("frame_index").to_numpy()
    hits = np.flatnonzero((scenes == scene) & (frames == frame_index))
    if hits.size == 0:
        if scene not in reader.scenes:
            raise ConfigError(f"{reader.path}: no scene {scene!r}; scenes: {', '.join(reader.scenes)}")
        count = int(np.count_nonzero(scenes == scene))
        raise ConfigError(f"{reader.path}: scene {scene!r} has frames 0..{count - 1}, not {frame_index}")
    return FrameRow.from_dict(table.slice(int(hits[0]), 1).to_pylist()[0])


def frame_picture(reader: TargetsReader, replay: SceneReplay, row: FrameRow,
                  cfg: PipelineConfig, fmt: str = "png") -> tuple[bytes, str]:
    """The gallery picture (PNG, or JPEG) of one index row, and its HTML caption."""
    aligned = replay.frame(row.frame_index, row.stamp_ns)
    written = row.row >= 0
    if written:
        image = reader.image(row.row)
        target, _observed, visible = reader.targets(row.row)
    else:
        image = decode_image(aligned.image.data, aligned.image.encoding, aligned.image.width, aligned.image.height)
        target, visible = None, np.zeros_like(reader.sector)
    projection = _projection(replay, aligned, image, cfg)
    title = (f"{replay.scene} #{row.frame_index}  t={format_stamp(row.stamp_ns)}"
             + ("" if written else f"  (dropped: {row.drop_reason})"))
    lines = _grid_lines(reader, row, replay.points_ref(aligned, cfg), cfg) if written else []
    png = render_frame(image, projection, target, visible, reader.sector, cfg.grid, cfg.qa.bands_m,
                       title, cfg.polar.range_max, fmt, lines)
    return png, _caption(replay.scene, row, projection)


def _grid_lines(reader: TargetsReader, row: FrameRow, points: np.ndarray | None,
               cfg: PipelineConfig) -> list[np.ndarray]:
    """The metre grid of the BEV, drawn at the seabed (the median height of the frame's points,
    most of which are seabed returns; the sonar's height without points) through the geometry
    the store holds for the frame."""
    z = float(np.median(points[:, 2])) if points is not None and len(points) else 0.0
    return grid_lines(cfg.grid, reader.camera(row.row), z)


def _projection(replay: SceneReplay, aligned: AlignedFrame, image: np.ndarray,
                cfg: PipelineConfig) -> Projection | None:
    points = replay.points_ref(aligned, cfg)
    T_camera_ref = replay.T_camera_ref()
    if points is None or T_camera_ref is None or replay.camera_info is None:
        return None
    height, width = image.shape[:2]
    return project_points(points, T_camera_ref, replay.camera_info, width, height)


def _caption(scene: str, row: FrameRow, projection: Projection | None) -> str:
    parts = [f'<a href="#{frame_anchor(scene, row.frame_index)}">{scene} #{row.frame_index}</a>']
    if row.sonar_residual_ns is not None:
        parts.append(f"t_sonar − t_rgb {row.sonar_residual_ns * 1e-6:+.1f} ms")
    parts.append(f"{row.scans_used} scans, {row.points_after:,} points")
    if row.frac_unknown is not None:
        parts.append(f"unknown {100 * row.frac_unknown:.1f} %")
    if projection is not None:
        parts.append(f"{projection.num_in_image:,} points inside the image")
    if row.flags:
        parts.append("flags: " + ", ".join(row.flags))
    return parts[0] + " · " + html.escape(" · ".join(parts[1:]))


def render_scene_frames(reader: TargetsReader, scene_log: SceneLog, frame_indices: Sequence[int],
                        cfg: PipelineConfig, fmt: str = "png") -> list[tuple[FrameRef, bytes, str]]:
    """Gallery pictures of some frames of one scene (the scene is read and aligned once)."""
    replay = replay_scene(scene_log, cfg, int(reader.session))
    out = []
    for frame_index in frame_indices:
        row = frame_row(reader, scene_log.scene, frame_index)
        png, caption = frame_picture(reader, replay, row, cfg, fmt)
        out.append((FrameRef(scene_log.scene, frame_index, row.stamp_ns), png, caption))
    return out


def render_one(session_dir: Path, scene: str, frame_index: int, raw_session_dir: Path | None,
               overrides: Sequence[str] = ()) -> bytes:
    """The gallery PNG of one frame of a built session."""
    reader = TargetsReader(session_dir)
    cfg = session_pipeline(reader, overrides)
    frame_row(reader, scene, frame_index)  # fail early, naming what exists
    logs = [s for s in scene_logs(reader.attrs, raw_session_dir) if s.scene == scene]
    (_ref, png, _caption), = render_scene_frames(reader, logs[0], [frame_index], cfg)
    return png


def scene_options(command: Callable[..., None]) -> Callable[..., None]:
    """The options every command on one built scene takes: which scene, where its targets and
    its raw log are (``render``, ``export-mcap``)."""
    for option in reversed((
        click.option("--session", "session_spec", required=True, help="Session number, e.g. 4."),
        click.option("--scene", required=True, help="Scene name (log file stem), e.g. scene_000."),
        click.option("--targets-root", type=click.Path(path_type=Path), default=DEFAULT_TARGETS_ROOT,
                     show_default=True, help="Where build-targets wrote session_NN/."),
        click.option("--raw-root", type=click.Path(path_type=Path), default=None,
                     help="Directory holding session_NN/ of the raw logs (default: where the build read them)."),
    )):
        command = option(command)
    return command


@click.command("render")
@scene_options
@click.option("--frame", "frame_index", required=True, type=click.IntRange(min=0),
              help="RGB frame index within the scene (as in frames.parquet).")
@click.option("--out", "out_path", type=click.Path(path_type=Path), default=None,
              help="PNG to write (default: <targets>/session_NN/qa/<scene>_<frame>.png).")
def render_command(session_spec: str, scene: str, frame_index: int, out_path: Path | None,
                   targets_root: Path, raw_root: Path | None) -> None:
    """Render the QA gallery picture of one frame."""
    sessions = parse_sessions(session_spec)
    if len(sessions) != 1:
        raise click.BadParameter("render takes one session", param_hint="--session")
    name = session_dirname(sessions[0])
    png = render_one(targets_root / name, scene, frame_index, raw_root / name if raw_root else None)
    path = out_path or targets_root / name / "qa" / f"{scene}_{frame_index:05d}.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(png)
    click.echo(f"wrote {path}")
