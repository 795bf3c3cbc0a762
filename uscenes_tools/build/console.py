"""The ``build-targets`` command: progress, the summary lines, the drops and warnings."""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path

import click

from ..config import PipelineConfig, load_pipeline
from ..errors import (
    StageError,
    UScenesError,
)
from ..rosio.source import DEFAULT_OPTIONS, ReaderOptions, reader_options
from ..sessions import DEFAULT_RAW_ROOT, DEFAULT_TARGETS_ROOT, parse_sessions, session_dirname
from .inputs import discover_scenes, skipped_inputs
from .session import BuildSummary, EmptySessionError, build_session, check_out_dir


def print_summary(summary: BuildSummary, min_written_fraction: float = 0.0, *, brief: bool = False) -> None:
    """The session's line, then what it needs under it. ``brief``: drops, clock notes and
    warnings are counted on the line instead of listed (the QA report lists them); the
    diagnoses, which say what to change, are still printed under it."""
    name = session_dirname(summary.session)
    low = ""
    if summary.frames_total and summary.written_fraction < min_written_fraction:
        low = (f"; warning: only {100 * summary.written_fraction:.0f} % written, under "
               f"store.min_written_fraction = {min_written_fraction:g} (the drops say why)")
    if summary.up_to_date:
        click.echo(f"{name}: up to date ({summary.frames_written} frames in {summary.out_dir}){low}")
    else:
        counts = _detail_counts(summary) if brief else ""
        click.echo(f"{name}: {summary.frames_written} of {summary.frames_total} frames written to "
                   f"{summary.out_dir} in {summary.seconds:.1f} s ({summary.frames_per_s:.0f} frames/s; "
                   f"{summary.scenes} scenes, {summary.scenes_reused} reused{_retried(summary)}){counts}{low}")
    _print_details(summary, brief=brief)


def _retried(summary: BuildSummary) -> str:
    """``, 1 retried after a worker died``: only the Dask executor retries scenes."""
    return f", {summary.scenes_retried} retried after a worker died" if summary.scenes_retried else ""


def _detail_counts(summary: BuildSummary) -> str:
    """``; dropped 13 (no_sonar_in_tolerance 13); 6 warnings``: the details as counts."""
    parts = []
    if summary.dropped:
        reasons = ", ".join(f"{reason} {count}" for reason, count in summary.dropped.items())
        parts.append(f"dropped {sum(summary.dropped.values())} ({reasons})")
    for what, lines in (("clock offset(s) corrected", summary.clock_corrections),
                        ("clock jump(s)", summary.clock_jumps), ("warning(s)", summary.problems)):
        if lines:
            parts.append(f"{len(lines)} {what}")
    return "".join(f"; {part}" for part in parts)


def _print_details(summary: BuildSummary, *, brief: bool = False) -> None:
    for line in summary.skipped:
        click.echo(f"  skipped {line}")
    if summary.up_to_date:
        return
    for diagnosis in summary.diagnoses:  # the one line that says what to change, first
        click.echo(f"  {diagnosis.line()}")
    if brief:
        return
    for reason, count in summary.dropped.items():
        click.echo(f"  dropped {count:6d}  {reason}")
    for line in summary.clock_corrections:
        click.echo(f"  clock offset corrected: {line}")
    for line in summary.clock_jumps:
        click.echo(f"  clock jump: {line}")
    for line in summary.problems:
        click.echo(f"  warning: {line}")


@click.command("build-targets")
@click.option("--session", "session_spec", required=True, help="4, 2,3,5-8 or all.")
@click.option("--raw-root", type=click.Path(path_type=Path), default=DEFAULT_RAW_ROOT, show_default=True,
              help="Directory holding session_NN/ folders of raw logs.")
@click.option("--out", "out_root", type=click.Path(path_type=Path), default=DEFAULT_TARGETS_ROOT,
              show_default=True, help="Output root; writes OUT/session_NN/.")
@click.option("--pipeline", default="uscenes", show_default=True, help="Bundled name or TOML path.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a definition value, e.g. --set time.sonar_tolerance_ms=80.")
@click.option("--workers", type=click.IntRange(min=1), default=min(2, os.cpu_count() or 1),
              show_default=True, help="Scenes built in parallel.")
@click.option("--executor", type=click.Choice(["pool", "dask"]), default="pool", show_default=True,
              help="pool: this machine's processes (--workers). dask: a Dask distributed cluster "
                   "(--scheduler; needs the cluster extra; docs/cluster.md).")
@click.option("--scheduler", metavar="ADDRESS",
              help="With --executor dask: local:N (a LocalCluster of N worker processes here; "
                   "default local:WORKERS), a scheduler address (tcp://host:8786) or a scheduler file (*.json).")
@click.option("--no-wait", is_flag=True,
              help="Fail at once if another build holds the session's lock, instead of waiting for it.")
@click.option("--brief", is_flag=True,
              help="One line per session: drops, clock notes and warnings counted, not listed "
                   "(diagnoses still printed; qa lists everything).")
@reader_options
def build_targets_command(session_spec: str, raw_root: Path, out_root: Path, pipeline: str,
                          overrides: tuple[str, ...], workers: int, no_wait: bool, brief: bool = False,
                          reader: ReaderOptions = DEFAULT_OPTIONS, executor: str = "pool",
                          scheduler: str | None = None) -> None:
    """Build BEV occupancy targets (Zarr v3 shards + Parquet index) for sessions."""
    if scheduler is not None and executor != "dask":
        raise click.UsageError("--scheduler needs --executor dask")
    cfg = load_pipeline(pipeline, list(overrides))
    command = " ".join(["uscenes-tools", *sys.argv[1:]])
    sessions = parse_sessions(session_spec)
    scene_counts = {s: len(discover_scenes(raw_root, s)) for s in sessions}  # fail before building
    for session in sessions:
        check_out_dir(Path(out_root) / session_dirname(session))
    report = _Report(raw_root, cfg.store.min_written_fraction, brief)
    if executor == "dask":
        _build_on_dask(sessions, scene_counts, raw_root, out_root, cfg, command, scheduler or f"local:{workers}",
                       no_wait, reader, report)
    else:
        _build_in_pool(sessions, scene_counts, raw_root, out_root, cfg, command, workers, no_wait, reader, report)
    report.raise_failures()


def _build_in_pool(sessions: list[int], scene_counts: dict[int, int], raw_root: Path, out_root: Path,
                   cfg: PipelineConfig, command: str, workers: int, no_wait: bool, reader: ReaderOptions,
                   report: _Report) -> None:
    """Session after session, each on this machine's process pool, a progress bar each."""
    from tqdm import tqdm

    for session in sessions:
        with tqdm(total=scene_counts[session], unit="scene", desc=session_dirname(session), leave=False) as bar:
            frames = 0

            def progress(scene: str, n: int, bar: tqdm = bar) -> None:
                nonlocal frames
                frames += n
                bar.set_postfix(scene=scene, frames=frames)
                bar.update(1)

            try:
                summary = build_session(session, raw_root, out_root, cfg, workers, progress, command,
                                        wait=not no_wait, notify=lambda m: tqdm.write(m, file=sys.stderr),
                                        reader=reader)
            except EmptySessionError as exc:  # the other sessions are still built
                bar.close()
                report.failed(session, exc)
                continue
        report.built(summary)


def _build_on_dask(sessions: list[int], scene_counts: dict[int, int], raw_root: Path, out_root: Path,
                   cfg: PipelineConfig, command: str, scheduler: str, no_wait: bool, reader: ReaderOptions,
                   report: _Report) -> None:
    """Every scene of every session on a Dask cluster at once; one progress bar over all
    scenes, fed by the futures; each session's lines as it ends."""
    from tqdm import tqdm

    try:
        from . import cluster
    except ModuleNotFoundError as exc:
        raise StageError(f"--executor dask needs {exc.name}: pip install 'uscenes-tools[cluster]'") from None

    def notify(message: str) -> None:
        tqdm.write(message, file=sys.stderr)

    with cluster.connect(scheduler, reader, notify) as connection:
        click.echo(cluster.workers_line(connection), err=True)
        with tqdm(total=sum(scene_counts.values()), unit="scene", desc="scenes", leave=False) as bar:
            frames = 0

            def progress(session: int, scene: str, n: int) -> None:
                nonlocal frames
                frames += n
                bar.set_postfix(scene=f"{session_dirname(session)}/{scene}", frames=frames)
                bar.update(1)

            for result in cluster.build_sessions(connection.client, sessions, raw_root, out_root, cfg, command,
                                                 wait=not no_wait, notify=notify, reader=reader,
                                                 progress=progress):
                with tqdm.external_write_mode():  # the lines above the bar, which goes on
                    if result.summary is not None:
                        report.built(result.summary)
                    else:
                        report.failed(result.session, result.error)


class _Report:
    """Each session's lines as it ends, and the sessions that failed, raised at the end."""

    def __init__(self, raw_root: Path, min_written_fraction: float, brief: bool) -> None:
        self.raw_root = raw_root
        self.min_written_fraction = min_written_fraction
        self.brief = brief
        self.failures: list[UScenesError] = []

    def built(self, summary: BuildSummary) -> None:
        print_summary(summary, self.min_written_fraction, brief=self.brief)

    def failed(self, session: int, error: UScenesError) -> None:
        """An empty session: its drops, as today. A scene that failed on a cluster: one line."""
        if isinstance(error, EmptySessionError):
            click.echo(f"{session_dirname(session)}: no frame written")
            _print_details(dataclasses.replace(error.summary, skipped=skipped_inputs(self.raw_root, session)))
        else:
            click.echo(f"{session_dirname(session)}: not built ({type(error).__name__}, below)")
        self.failures.append(error)

    def raise_failures(self) -> None:
        if len(self.failures) == 1:
            raise self.failures[0]
        if self.failures:
            raise StageError(" | ".join(str(exc) for exc in self.failures))
