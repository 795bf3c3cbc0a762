"""``uscenes-tools qa``: the dataset QA report of one built session (HTML + JSON).

``run_qa`` reads the session's targets (``TargetsReader``), its frame index, and the raw logs
the targets were built from (found through the provenance), computes the findings
(``findings``), the flags and verdicts (``flags``), the figures and the gallery, and writes
``<targets>/session_NN/qa/report.html`` (self-contained) and ``qa.json`` (the same findings).

Order of work, so memory stays bounded by one scene: the index decides the gallery frames;
then each scene's log is read once for its header stamps (inputs, clocks) and, only for scenes
with gallery frames, a second time through the pipeline's reader to re-align and re-accumulate
those frames (same seeds as the build, so the same points); then the grids are streamed shard
by shard for the heatmaps and fractions.
"""

from __future__ import annotations

import html
import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import click
import numpy as np

from .. import __version__
from ..clocks import MS, aligned_stamps, clock_report
from ..config import PipelineConfig
from ..diagnose import Diagnosis
from ..errors import UScenesError
from ..files import write_text_atomic
from ..sessions import DEFAULT_TARGETS_ROOT, parse_sessions, session_dirname
from ..store import TargetsReader, session_pipeline
from ..targets_format import FREE, OCCUPIED, UNKNOWN
from . import figures as fig
from . import flags as rules
from .findings import (
    VERDICTS,
    CellFractions,
    FileInputs,
    FrameColumns,
    GalleryPick,
    InvariantFindings,
    QAReport,
    SimulationFindings,
    TargetFindings,
    TopicClock,
    accumulation_findings,
    alignment_findings,
    diagnosis_flags,
    drop_findings,
    index_fractions,
    topic_clock,
    unknown_fraction_outliers,
    worst,
)
from .inputs import (
    SceneLog,
    TopicSamples,
    changed_since_build,
    file_inputs,
    read_topic_samples,
    scene_logs,
)
from .page import GalleryEntry, report_page
from .render import render_scene_frames

log = logging.getLogger(__name__)

QA_FORMAT = "uscenes-qa"
QA_FORMAT_VERSION = 1
QA_DIR = "qa"
REPORT_NAME = "report.html"
JSON_NAME = "qa.json"


@dataclass(frozen=True)
class QAResult:
    """What ``run_qa`` wrote."""

    report: QAReport
    html_path: Path
    json_path: Path


@dataclass(frozen=True)
class SceneEvidence:
    """What QA took from one scene's raw log."""

    inputs: FileInputs
    clocks: tuple[TopicClock, ...]
    samples: dict[str, TopicSamples]


# --------------------------------------------------------------------------------------------
# Configuration


# --------------------------------------------------------------------------------------------
# Scenes: inputs and clocks


def read_scene(scene_log: SceneLog, cfg: PipelineConfig) -> SceneEvidence:
    """Inputs and clocks of one scene from its raw log (one pass over the messages)."""
    samples, problems = read_topic_samples(scene_log.path)
    changed = changed_since_build(scene_log)
    if changed:
        problems = [changed, *problems]
    inputs = file_inputs(scene_log, samples, problems, cfg.qa.gap_factor)
    return SceneEvidence(inputs, scene_clocks(scene_log.scene, samples, cfg), samples)


def clock_topics(cfg: PipelineConfig) -> tuple[str, ...]:
    """The topics whose stamps alignment uses (and may correct)."""
    pose = cfg.topics.tf if cfg.topics.pose_type == "tf" else cfg.topics.pose
    return (cfg.topics.image, cfg.topics.sonar, pose)


def scene_clocks(scene: str, samples: dict[str, TopicSamples], cfg: PipelineConfig) -> tuple[TopicClock, ...]:
    """Per aligned topic: latency, the correction alignment applies, and jump locations.

    The correction comes from ``clocks.clock_report``, the function alignment calls, on the
    same stamps and log times, so the report shows what the build did.
    """
    out = []
    jump_ns = cfg.qa.clock_jump_ms * MS
    for topic in clock_topics(cfg):
        s = samples.get(topic)
        if s is None or s.stamps_ns.size == 0:
            continue
        applied = clock_report(topic, s.stamps_ns, s.log_times_ns, cfg.time, jump_ns)
        out.append(topic_clock(scene, topic, s.stamps_ns, s.log_times_ns, applied.offset_ns, jump_ns))
    return tuple(out)


def corrected_scan_stamps(evidence: SceneEvidence, cfg: PipelineConfig) -> np.ndarray:
    """(S,) int64 sorted unique sonar stamps as alignment uses them (clock correction applied)."""
    samples = evidence.samples.get(cfg.topics.sonar)
    if samples is None:
        return np.zeros(0, np.int64)
    # The same per-segment correction alignment applies (a clock jump splits the topic).
    report = clock_report(cfg.topics.sonar, samples.stamps_ns, samples.log_times_ns, cfg.time,
                          cfg.qa.clock_jump_ms * MS)
    return np.unique(aligned_stamps(samples.stamps_ns, samples.log_times_ns, report, cfg.time))


# --------------------------------------------------------------------------------------------
# Targets: streamed over shards


@dataclass(frozen=True)
class GridSums:
    """Per-cell counts over all written frames, and the recomputed sector fractions."""

    occupied: np.ndarray  # (X, Y) int64
    observed: np.ndarray  # (X, Y) int64
    visible: np.ndarray  # (X, Y) int64
    frames: int
    fractions: CellFractions  # over sector cells, mean over frames
    visible_fraction: float  # mean fraction of sector cells visible
    observed_visible_fraction: float  # mean fraction of visible cells observed


def grid_sums(reader: TargetsReader) -> GridSums:
    """Stream the grids shard by shard (memory: one shard)."""
    shape = reader.sector.shape
    occupied, observed, visible = (np.zeros(shape, np.int64) for _ in range(3))
    sector = reader.sector
    counts = np.zeros(5)  # occupied, free, unknown (sector cells), visible cells, visible & observed
    for start, stop in reader.shard_ranges():
        block = reader.read_block(start, stop)
        occupied += np.count_nonzero(block.grid == OCCUPIED, axis=0)
        observed += np.count_nonzero(block.observed, axis=0)
        visible += np.count_nonzero(block.visible, axis=0)
        in_sector = block.grid[:, sector]
        counts += [np.count_nonzero(in_sector == OCCUPIED), np.count_nonzero(in_sector == FREE),
                   np.count_nonzero(in_sector == UNKNOWN), np.count_nonzero(block.visible),
                   np.count_nonzero(block.visible & block.observed)]
    n = len(reader)
    cells = max(int(sector.sum()), 1) * max(n, 1)
    nan = float("nan")
    fractions = CellFractions(*(counts[:3] / cells)) if n else CellFractions(nan, nan, nan)
    return GridSums(occupied, observed, visible, n, fractions,
                    counts[3] / cells if n else nan, counts[4] / counts[3] if counts[3] else nan)


def target_findings(cols: FrameColumns, sums: GridSums, cfg: PipelineConfig) -> TargetFindings:
    by_scene = {s: index_fractions(cols, cols.scene == s) for s in cols.scenes()}
    unknown = {s: f.unknown for s, f in by_scene.items() if f.unknown == f.unknown}
    return TargetFindings(sums.frames, index_fractions(cols, np.ones(len(cols), bool)), by_scene,
                          sums.fractions, float(sums.visible_fraction), float(sums.observed_visible_fraction),
                          unknown_fraction_outliers(unknown, cfg.qa.unknown_fraction_z))


# --------------------------------------------------------------------------------------------
# Gallery selection (from the index alone)


GALLERY_EXTREMES = (
    ("fewest points ray cast", lambda c: c.points_after.astype(np.float64)),
    ("most unknown cells", lambda c: -c.frac_unknown),
    ("largest pose interpolation gap", lambda c: -np.nan_to_num(c.pose_gap_ns)),
    ("largest sonar residual", lambda c: -np.abs(np.nan_to_num(c.sonar_residual_ns))),
)


def choose_gallery(cols: FrameColumns, count: int) -> tuple[GalleryPick, ...]:
    """Up to ``count`` written frames: first the extremes a dataset engineer wants to see
    (fewest points, most unknown, largest pose gap, largest residual; at most half of the
    gallery, and only where the frame stands out from the median), then frames spread evenly
    over the session. Deterministic; in index order.
    """
    written = np.flatnonzero(cols.written)
    if count <= 0 or written.size == 0:
        return ()
    reasons: dict[int, str] = {}
    for reason, key_of in GALLERY_EXTREMES:
        key = key_of(cols)[written]
        k = int(written[np.argmin(key)])
        if key.min() < np.median(key) and k not in reasons and len(reasons) < count // 2:
            reasons[k] = reason
    spread = written[np.linspace(0, written.size - 1, num=min(count, written.size)).round().astype(int)]
    for k in spread:
        if len(reasons) < count:
            reasons.setdefault(int(k), "evenly spread over the session")
    return tuple(GalleryPick(cols.ref(k), reasons[k]) for k in sorted(reasons))


# --------------------------------------------------------------------------------------------
# Figures


def clock_figure(evidence: Sequence[SceneEvidence], cfg: PipelineConfig) -> bytes:
    panels = []
    for topic in clock_topics(cfg):
        lines, jumps = [], []
        for ev in evidence:
            s = ev.samples.get(topic)
            if s is None or s.stamps_ns.size == 0:
                continue
            t0 = int(s.log_times_ns.min())
            lines.append((ev.inputs.scene, (s.log_times_ns - t0) * 1e-9, (s.log_times_ns - s.stamps_ns) * 1e-6))
            jumps += [(j.stamp_ns - t0) * 1e-9 for c in ev.clocks if c.topic == topic for j in c.jumps]
        if lines:
            panels.append((topic, lines, jumps))
    return fig.clock_series(panels, cfg.time.clock_offset_threshold_ms) if panels else b""


def report_figures(cols: FrameColumns, evidence: Sequence[SceneEvidence], sums: GridSums,
                   sector: np.ndarray, report: QAReport, cfg: PipelineConfig) -> dict[str, bytes]:
    w = cols.written
    ms = 1e-6
    tol, gap = cfg.time.sonar_tolerance_ms, cfg.time.max_pose_gap_ms
    out = {
        "clocks": clock_figure(evidence, cfg),
        "alignment": fig.histograms([
            ("paired sonar: t_sonar − t_rgb", cols.sonar_residual_ns[w] * ms, "ms",
             [(-tol, "± time.sonar_tolerance_ms"), (tol, "")]),
            ("pose interpolation gap", cols.pose_gap_ns[w] * ms, "ms",
             [(cfg.qa.max_pose_gap_warn_ms, "qa.max_pose_gap_warn_ms"), (gap, "time.max_pose_gap_ms")])]),
        "accumulation": fig.histograms([
            ("points ray cast", cols.points_after[w], "points",
             [(cfg.qa.min_points_warn, "qa.min_points_warn")]),
            ("scans used", cols.scans_used[w], "scans", []),
            ("points before subsampling", cols.points_before[w], "points", [])]),
    }
    scenes = list(report.drops.by_scene)
    reasons = ["written", *report.drops.by_reason]
    out["drops"] = fig.stacked_bars(
        scenes, {r: [report.drops.by_scene[s].get(r, 0) for s in scenes] for r in reasons},
        "RGB frames", "frames per scene", {"written": "#2e7d32"})
    by_scene = report.targets.by_scene
    out["fractions"] = fig.stacked_bars(
        list(by_scene), {state: [getattr(f, state) for f in by_scene.values()]
                         for state in ("occupied", "free", "unknown")},
        "fraction of sector cells", "mean cell states per scene", fig.STATE_COLOURS)
    if sums.frames:
        n = sums.frames
        out["heatmaps"] = fig.heatmaps(
            {"occupied": sums.occupied / n, "observed (free or occupied)": sums.observed / n,
             "camera-visible": sums.visible / n}, cfg.grid, sector, f"{n} written targets")
    return out


# --------------------------------------------------------------------------------------------
# The report


def run_qa(session_dir: Path, raw_session_dir: Path | None = None, overrides: Sequence[str] = (),
           out_dir: Path | None = None) -> QAResult:
    """Write ``qa/report.html`` and ``qa/qa.json`` for the built session at ``session_dir``.

    ``raw_session_dir`` relocates the raw logs (default: the paths in the provenance).
    Raises ``FormatError`` for a session that is not a complete targets store and
    ``LogReadError`` for a raw log that is missing or unreadable.
    """
    from ..validate import validate_session

    reader = TargetsReader(session_dir)
    cfg = session_pipeline(reader, overrides)
    cols = FrameColumns.from_table(reader.index_all)
    logs = scene_logs(reader.attrs, raw_session_dir)
    evidence = [read_scene(s, cfg) for s in logs]
    picks = choose_gallery(cols, cfg.qa.gallery_frames)
    sums = grid_sums(reader)
    validation = validate_session(reader.path)
    invariants = InvariantFindings(validation.ok, tuple(validation.checks), tuple(validation.problems))
    simulation = simulation_findings(reader, cols, evidence, logs, cfg)
    report = assemble(reader, cols, evidence, sums, invariants, simulation, picks, cfg,
                      raw_session_dir)
    gallery = gallery_entries(reader, logs, picks, cfg)
    html = report_page(report, cols, report_figures(cols, evidence, sums, reader.sector, report, cfg), gallery)
    return write_outputs(report, html, out_dir or reader.path / QA_DIR)


def simulation_findings(reader: TargetsReader, cols: FrameColumns, evidence: Sequence[SceneEvidence],
                        logs: Sequence[SceneLog], cfg: PipelineConfig) -> SimulationFindings | None:
    """Agreement with the simulator's truth, when the raw logs come with truth files."""
    from .simcheck import simulation_check

    return simulation_check(reader, cols, [e.inputs for e in evidence],
                            [c for e in evidence for c in e.clocks], logs, cfg)


def assemble(reader: TargetsReader, cols: FrameColumns, evidence: Sequence[SceneEvidence],
             sums: GridSums, invariants: InvariantFindings, simulation: SimulationFindings | None,
             gallery: tuple[GalleryPick, ...], cfg: PipelineConfig, raw_session_dir: Path | None) -> QAReport:
    """Findings -> flags -> checks -> the ``QAReport`` record."""
    inputs = tuple(e.inputs for e in evidence)
    clocks = tuple(c for e in evidence for c in e.clocks)
    alignment = alignment_findings(cols, cfg.time.sonar_tolerance_ms * MS, cfg.time.max_pose_gap_ms * MS)
    drops = drop_findings(cols)
    accumulation = accumulation_findings(cols, cfg.accumulate.num_points, cfg.qa.min_points_warn,
                                         {e.inputs.scene: corrected_scan_stamps(e, cfg) for e in evidence})
    targets = target_findings(cols, sums, cfg)
    diagnoses = tuple(Diagnosis.from_dict(d) for d in reader.attrs.get("diagnoses", ()))
    flags = (diagnosis_flags(diagnoses, cols, cfg.qa.max_drop_fraction_fail)
             + rules.input_flags(inputs, cols, cfg) + rules.clock_flags(clocks, cols, cfg)
             + rules.pose_gap_flags(cols, cfg) + rules.drop_flags(drops, cols, cfg)
             + rules.point_flags(cols, cfg) + rules.unknown_flags(targets, cols, cfg)
             + rules.invariant_flags(invariants) + rules.simulation_flags(simulation, cfg))
    flags = sorted(flags, key=lambda f: -VERDICTS.index(f.severity))  # stable: fail, warn, info
    checks = rules.checks(flags, inputs, alignment, drops, accumulation, targets, invariants, simulation, cfg)
    raw_dir = str(raw_session_dir) if raw_session_dir else str(Path(inputs[0].path).parent) if inputs else ""
    return QAReport(
        format=QA_FORMAT, format_version=QA_FORMAT_VERSION, session=int(reader.session),
        session_dir=str(reader.path), raw_dir=raw_dir, pipeline=cfg.name,
        pipeline_digest=str(reader.attrs.get("pipeline_digest", cfg.digest())),
        provenance={**reader.attrs["provenance"], "qa_code_version": __version__},
        verdict=worst([c.verdict for c in checks]), checks=checks, flags=tuple(flags), inputs=inputs,
        clocks=clocks, alignment=alignment, drops=drops, accumulation=accumulation, targets=targets,
        invariants=invariants, simulation=simulation, gallery=gallery, diagnoses=diagnoses)


def gallery_entries(reader: TargetsReader, logs: Sequence[SceneLog], picks: Sequence[GalleryPick],
                    cfg: PipelineConfig) -> list[GalleryEntry]:
    """The gallery pictures, re-accumulating the points of each scene's chosen frames."""
    if not picks:
        return []
    entries = []
    for scene_log in logs:
        wanted = [p for p in picks if p.frame.scene == scene_log.scene]
        if not wanted:
            continue
        # JPEG: the pictures are mostly photograph, and the report stays a few MB.
        pictures = render_scene_frames(reader, scene_log, [p.frame.frame for p in wanted], cfg, "jpeg")
        for pick, (ref, png, caption) in zip(wanted, pictures, strict=True):
            entries.append(GalleryEntry(ref, png, f"<b>{html.escape(pick.reason)}</b> · {caption}"))
    return entries


def write_outputs(report: QAReport, html: str, out_dir: Path) -> QAResult:
    """``qa.json`` and ``report.html``, each written to a temporary name and renamed."""
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path, html_path = out_dir / JSON_NAME, out_dir / REPORT_NAME
    write_text_atomic(json_path, json.dumps(report.to_dict(), indent=1, allow_nan=False) + "\n")
    write_text_atomic(html_path, html)
    return QAResult(report, html_path, json_path)


# --------------------------------------------------------------------------------------------
# CLI


def print_result(result: QAResult) -> None:
    """The CLI's closing lines: verdicts and where the report is."""
    r = result.report
    click.echo(f"{session_dirname(r.session)}: QA verdict {r.verdict.upper()} "
               f"({len(r.flags)} flag(s))")
    for check in r.checks:
        click.echo(f"  {check.verdict.upper():4s}  {check.name:16s} {check.summary}")
    click.echo(f"report: {result.html_path.resolve()}")
    click.echo(f"json:   {result.json_path.resolve()}")


@click.command("qa")
@click.option("--session", "session_spec", required=True, help="4, 2,3,5-8 or all.")
@click.option("--raw-root", type=click.Path(path_type=Path), default=None,
              help="Directory holding session_NN/ of the raw logs (default: where the build read them).")
@click.option("--out", "out_root", type=click.Path(path_type=Path), default=DEFAULT_TARGETS_ROOT,
              show_default=True, help="Targets root (as build-targets --out); writes OUT/session_NN/qa/.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a threshold of the session's definition, e.g. --set qa.min_points_warn=4096.")
def qa_command(session_spec: str, raw_root: Path | None, out_root: Path, overrides: tuple[str, ...]) -> None:
    """Write a dataset QA report (HTML + JSON) for built sessions; exit status 1 when a
    session's verdict is FAIL (after every report is written)."""
    failed = []
    for session in parse_sessions(session_spec):
        name = session_dirname(session)
        raw_dir = raw_root / name if raw_root is not None else None
        result = run_qa(out_root / name, raw_dir, overrides)
        print_result(result)
        if result.report.verdict == "fail":
            failed.append(f"{name} ({', '.join(c.name for c in result.report.checks if c.verdict == 'fail')})")
    if failed:
        raise QAFailed(failed)


class QAFailed(UScenesError):
    """A QA verdict is FAIL: the CLI exits with status 1 (2 is for errors)."""

    exit_code = 1

    def __init__(self, sessions: Sequence[str]) -> None:
        super().__init__(f"QA verdict FAIL for {'; '.join(sessions)}: see the failing checks above")

