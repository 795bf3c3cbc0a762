"""``uscenes-tools synth``: simulate sessions of raw ROV logs with known truth.

``synthesize(out, params)`` runs every scene of the requested sessions (in a process pool if
``workers > 1``; the output does not depend on scheduling), writes each scene's log, truth and
completion record atomically, skips scenes already complete with the same parameters, and
writes ``out/manifest.json`` last. ``synth_command`` is the thin click shell around it.
"""

from __future__ import annotations

import logging
import multiprocessing
import queue
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import click
from tqdm import tqdm

from .. import __version__
from ..config import PipelineConfig, load_pipeline
from ..errors import ConfigError, LogWriteError
from ..files import write_json_atomic
from ..sessions import parse_sessions
from .manifest import (
    Manifest,
    SceneEntry,
    read_scene_record,
    scene_paths,
    write_manifest,
)
from .params import LOG_FORMATS, SIM_MODEL_VERSION, SynthParams
from .recording import write_recording
from .scene import SceneSpec, simulate_scene
from .truth import save_truth
from .water import conditions_for

log = logging.getLogger(__name__)

PROGRESS_BATCH = 8  # frames per progress message from a worker process


@dataclass(frozen=True)
class SynthReport:
    """What a run did (wall-clock figures: for the CLI's summary, not for the manifest)."""

    manifest: Manifest
    manifest_path: Path
    simulated: int  # scenes simulated in this run
    skipped: int  # scenes found complete
    frames: int  # RGB frames of the simulated scenes
    seconds: float

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0


def synthesize(out: Path, params: SynthParams, progress: bool = True, workers: int = 1) -> Manifest:
    """Simulate ``params.sessions`` into ``out`` and return the manifest written there."""
    return synthesize_report(out, params, progress, workers).manifest


def synthesize_report(out: Path, params: SynthParams, progress: bool = True,
                      workers: int = 1) -> SynthReport:
    """``synthesize`` with the run's figures (scenes simulated/skipped, frames, seconds)."""
    out = Path(out)
    cfg = load_pipeline(params.pipeline)
    prepare_out_dir(out)
    (out / "manifest.json").unlink(missing_ok=True)  # incomplete until written again
    specs = [SceneSpec(s, i) for s in params.sessions for i in range(params.scenes_per_session)]
    done = {spec: entry for spec in specs if (entry := complete_entry(out, spec, params))}
    todo = [spec for spec in specs if spec not in done]
    log.info("%d scenes: %d to simulate, %d complete", len(specs), len(todo), len(done))
    started = time.perf_counter()
    with _progress_bar(progress, specs, params, done) as bar:
        done.update(_run_scenes(out, todo, params, workers, bar.update))
        bar.total = bar.n  # the estimate was seconds x rate; now the count is known
        bar.refresh()
    seconds = time.perf_counter() - started
    manifest = build_manifest(params, cfg, [done[spec] for spec in specs])
    path = write_manifest(out, manifest)
    frames = sum(done[spec].frames for spec in todo)
    return SynthReport(manifest, path, len(todo), len(specs) - len(todo), frames, seconds)


def prepare_out_dir(out: Path) -> None:
    """Create ``out`` and prove it writable; ``LogWriteError`` naming it otherwise."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write-test-"):
            pass
    except OSError as exc:
        why = exc.strerror or exc
        raise LogWriteError(f"output directory {out} is not writable: {why}") from exc


def complete_entry(out: Path, spec: SceneSpec, params: SynthParams) -> SceneEntry | None:
    """The scene's manifest entry if it is complete with these parameters, else None."""
    paths = scene_paths(out, spec.session, spec.name, params.fmt)
    entry = read_scene_record(paths["record"])
    if entry is None or entry.digest != params.scene_digest(spec.session, spec.index):
        return None
    return entry if paths["log"].exists() and paths["truth"].is_file() else None


def run_scene(out: Path, spec: SceneSpec, params: SynthParams,
              on_frame: Callable[[int], None] | None = None) -> SceneEntry:
    """Simulate one scene and write its log, truth and completion record (in that order)."""
    cfg = load_pipeline(params.pipeline)
    sim = simulate_scene(spec, params, cfg, on_frame)
    paths = scene_paths(out, spec.session, spec.name, params.fmt)
    paths["log"].parent.mkdir(parents=True, exist_ok=True)
    paths["record"].unlink(missing_ok=True)
    write_recording(sim.recording, paths["log"], params.fmt)
    save_truth(paths["truth"], sim.truth)
    meta = sim.truth.meta
    entry = SceneEntry(
        session=spec.session, name=spec.name, file=_relative(paths["log"], out),
        format=params.fmt, truth=_relative(paths["truth"], out),
        digest=params.scene_digest(spec.session, spec.index), start_ns=meta["start_ns"],
        end_ns=meta["end_ns"], duration_s=params.seconds, trajectory_kind=meta["trajectory_kind"],
        focus=meta["focus"], frames=sim.frames, messages=sim.recording.counts(),
        faults=meta["faults"])
    write_json_atomic(paths["record"], entry.to_dict())
    return entry


def _relative(path: Path, out: Path) -> str:
    return path.relative_to(out).as_posix()


def build_manifest(params: SynthParams, cfg: PipelineConfig, entries: list[SceneEntry]) -> Manifest:
    sessions: dict[str, dict] = {}
    for session in params.sessions:
        scenes = [e.to_dict() for e in entries if e.session == session]
        sessions[str(session)] = {"conditions": conditions_for(session).to_dict(), "scenes": scenes}
    pipeline = {"name": cfg.name, "digest": cfg.digest(), "topics": cfg.to_dict()["topics"],
                "frames": cfg.to_dict()["frames"]}
    return Manifest(params=params.to_dict(), command=command_line(params), code_version=__version__,
                    model_version=SIM_MODEL_VERSION, pipeline=pipeline, sessions=sessions)


def command_line(params: SynthParams) -> str:
    """The ``uscenes-tools synth`` options that reproduce ``params`` (``--out`` left out)."""
    parts = ["uscenes-tools synth", f"--sessions {','.join(map(str, params.sessions))}",
             f"--scenes-per-session {params.scenes_per_session}", f"--seconds {params.seconds:g}",
             f"--format {params.fmt}", f"--seed {params.seed}", f"--width {params.width}",
             f"--height {params.height}", f"--camera-hz {params.camera_hz:g}"]
    parts += [flag for flag, on in (("--organized", params.organized),
                                    ("--intensity", params.intensity),
                                    ("--no-faults", not params.faults)) if on]
    if params.sonar_clock_offset_s:
        parts.append(f"--sonar-clock-offset {params.sonar_clock_offset_s:g}")
    if params.pipeline != "uscenes":
        parts.append(f"--pipeline {params.pipeline}")
    return " ".join(parts)


def _run_scenes(out: Path, todo: list[SceneSpec], params: SynthParams, workers: int,
                on_frames: Callable[[int], None]) -> dict[SceneSpec, SceneEntry]:
    if workers <= 1 or len(todo) <= 1:
        return {spec: run_scene(out, spec, params, on_frames) for spec in todo}
    return _run_pool(out, todo, params, workers, on_frames)


def _run_pool(out: Path, todo: list[SceneSpec], params: SynthParams, workers: int,
              on_frames: Callable[[int], None]) -> dict[SceneSpec, SceneEntry]:
    """Scenes in ``workers`` spawned processes (open3d and numba do not survive a fork)."""
    context = multiprocessing.get_context("spawn")
    frames = context.Queue()
    results: dict[SceneSpec, SceneEntry] = {}
    with ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker,
                             initargs=(frames, workers)) as pool:
        pending: dict[Future, SceneSpec] = {
            pool.submit(_worker_scene, out, spec, params): spec for spec in todo}
        while pending:
            finished, _ = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            _drain(frames, on_frames)
            for future in finished:
                results[pending.pop(future)] = future.result()
        _drain(frames, on_frames)
    return results


_WORKER_QUEUE = None


def _init_worker(frames: multiprocessing.Queue, workers: int) -> None:
    """Share the cores between the workers, and keep the progress queue."""
    global _WORKER_QUEUE
    import numba

    from .caster import set_cast_threads

    _WORKER_QUEUE = frames
    threads = max(1, numba.config.NUMBA_NUM_THREADS // workers)
    numba.set_num_threads(threads)
    set_cast_threads(threads)


def _worker_scene(out: Path, spec: SceneSpec, params: SynthParams) -> SceneEntry:
    pending = [0]

    def on_frame(n: int) -> None:
        pending[0] += n
        if pending[0] >= PROGRESS_BATCH:
            _WORKER_QUEUE.put(pending[0])
            pending[0] = 0

    entry = run_scene(out, spec, params, on_frame)
    _WORKER_QUEUE.put(pending[0])
    return entry


def _drain(frames: multiprocessing.Queue, on_frames: Callable[[int], None]) -> None:
    while True:
        try:
            on_frames(frames.get_nowait())
        except queue.Empty:
            return


def _progress_bar(progress: bool, specs: list[SceneSpec], params: SynthParams,
                  done: dict[SceneSpec, SceneEntry]) -> tqdm:
    """A bar over RGB frames: complete scenes count at once, the others as they render."""
    expected = round(params.seconds * params.camera_hz)
    total = sum(done[s].frames if s in done else expected for s in specs)
    bar = tqdm(total=total, unit="frame", desc="synth", disable=not progress, dynamic_ncols=True)
    bar.update(sum(e.frames for e in done.values()))
    return bar


# -- command line ---------------------------------------------------------------------------
def _sessions_option(ctx: click.Context, param: click.Parameter, value: str) -> tuple[int, ...]:
    try:
        return parse_sessions(value)
    except ConfigError as exc:
        raise click.BadParameter(str(exc), ctx, param) from None


def _positive(ctx: click.Context, param: click.Parameter, value: float) -> float:
    if value <= 0:
        raise click.BadParameter(f"must be > 0, got {value:g}", ctx, param)
    return value


@click.command("synth")
@click.option("--out", "out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Output directory (created): session_NN/<scene>.* and manifest.json.")
@click.option("--sessions", default="2-8", show_default=True, callback=_sessions_option,
              help="Sessions to simulate: 4, 2,3,5 or 2-8 (USCenes sessions are 2..8).")
@click.option("--scenes-per-session", default=2, show_default=True, type=click.IntRange(1, 1000))
@click.option("--seconds", default=30.0, show_default=True, type=float, callback=_positive,
              help="Length of each scene in seconds.")
@click.option("--format", "fmt", default="mcap", show_default=True, type=click.Choice(LOG_FORMATS),
              help="mcap (ROS 2 MCAP), db3 (ROS 2 rosbag2 sqlite3 directory), bag (ROS 1).")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(0, 2**63 - 1))
@click.option("--width", default=640, show_default=True, type=click.IntRange(32, 4096))
@click.option("--height", default=360, show_default=True, type=click.IntRange(32, 4096))
@click.option("--camera-hz", default=12.0, show_default=True, type=click.FloatRange(10.0, 15.0))
@click.option("--organized", is_flag=True, help="Sonar as an organized 64 x 256 cloud with NaN.")
@click.option("--intensity", is_flag=True, help="Add the float32 intensity field to the sonar.")
@click.option("--no-faults", is_flag=True, help="No dropped or duplicated messages.")
@click.option("--sonar-clock-offset", default=0.0, show_default=True, type=float,
              help="Seconds the sonar's device clock is ahead of true time.")
@click.option("--pipeline", default="uscenes", show_default=True,
              help="Pipeline definition (name or TOML path) whose topics and frame ids to write.")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(1, 64),
              help="Scenes simulated in parallel processes (each also uses threads).")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def synth_command(out: Path, sessions: tuple[int, ...], scenes_per_session: int, seconds: float,
                  fmt: str, seed: int, width: int, height: int, camera_hz: float, organized: bool,
                  intensity: bool, no_faults: bool, sonar_clock_offset: float, pipeline: str,
                  workers: int, no_progress: bool) -> None:
    """Simulate raw ROV logs (RGB + 3D sonar + pose) with known truth."""
    try:
        load_pipeline(pipeline)
    except ConfigError as exc:
        raise click.BadParameter(str(exc), param_hint="'--pipeline'") from None
    _check_out(out)
    try:
        params = SynthParams(sessions=sessions, scenes_per_session=scenes_per_session,
                             seconds=seconds, fmt=fmt, seed=seed, width=width, height=height,
                             camera_hz=camera_hz, organized=organized, intensity=intensity,
                             faults=not no_faults, sonar_clock_offset_s=sonar_clock_offset,
                             pipeline=pipeline)
    except ConfigError as exc:
        raise click.UsageError(str(exc)) from None
    report = synthesize_report(out, params, progress=not no_progress, workers=workers)
    m = report.manifest
    click.echo(f"synth: {len(m.scenes)} scenes in {len(m.sessions)} sessions -> "
               f"{report.manifest_path}")
    click.echo(f"  simulated {report.simulated} scenes ({report.skipped} already complete), "
               f"{report.frames} RGB frames in {report.seconds:.1f} s = "
               f"{report.frames_per_second:.1f} frames/s")


def _check_out(out: Path) -> None:
    """--out must be a directory we can create and write into."""
    try:
        prepare_out_dir(out)
    except LogWriteError as exc:
        raise click.BadParameter(str(exc), param_hint="'--out'") from None


__all__ = ["SynthParams", "SynthReport", "synth_command", "synthesize"]
