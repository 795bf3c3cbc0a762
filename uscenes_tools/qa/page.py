"""The QA report page: summary first, then one section per aspect, then the frames table.

Every flag and gallery entry links to the frames concerned: rows of the frames table carry the
id ``frame-<scene>-<index>`` and gallery figures ``gallery-<scene>-<index>``, so a browser
jumps to (and highlights) the row. The page is built from the ``QAReport`` record (the same
that ``qa.json`` holds), the per-frame columns of the index and the figures as PNG bytes.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from ..errors import format_stamp
from . import html as h
from .findings import (
    Distribution,
    FileInputs,
    Flag,
    FrameColumns,
    FrameRef,
    QAReport,
    TopicClock,
    frame_anchor,
)

MAX_FLAG_LINKS = 12  # frames linked inline per flag; the frames table lists all of them
MAX_TABLE_ROWS = 2000  # frames table rows (flagged frames first, then gallery frames)


@dataclass(frozen=True)
class GalleryEntry:
    ref: FrameRef
    png: bytes
    caption: str  # HTML


def gallery_anchor(scene: str, frame: int) -> str:
    return f"gallery-{scene}-{frame}"


def report_page(report: QAReport, cols: FrameColumns, figures: Mapping[str, bytes],
                gallery: Sequence[GalleryEntry]) -> str:
    """The whole self-contained HTML document."""
    sections = [
        ("summary", "Summary", _summary(report)),
        ("inputs", "Inputs", _inputs(report.inputs)),
        ("clocks", "Clocks", _clocks(report, figures)),
        ("alignment", "Alignment", _alignment(report, figures)),
        ("drops", "Dropped frames", _drops(report, figures)),
        ("accumulation", "Accumulation", _accumulation(report, figures)),
        ("targets", "Targets", _targets(report, figures)),
        ("gallery", "Gallery", _gallery(gallery)),
        ("invariants", "Invariants", _invariants(report)),
        ("simulation", "Simulator truth", _simulation(report)),
        ("frames", "Frames", _frames(report, cols, gallery)),
    ]
    body = "".join(h.section(anchor, title, lead, content) for anchor, title, (lead, content) in sections)
    nav = [(anchor, title) for anchor, title, _ in sections]
    meta = (f"pipeline <code>{h.esc(report.pipeline)}</code> ({h.esc(report.pipeline_digest[:12])}) · "
            f"targets {h.esc(report.session_dir)} · raw logs {h.esc(report.raw_dir)} · "
            f"built by {h.esc(report.provenance.get('code_version', '?'))}")
    return h.page(f"USCenes QA — session {report.session:02d}", meta, nav, body)


# --------------------------------------------------------------------------------------------
# Summary and flags


def _summary(report: QAReport) -> tuple[str, str]:
    rows = [[h.link(c.section, c.name), h.badge(c.verdict), h.esc(c.summary)] for c in report.checks]
    verdict = (f'<div class="verdict">Overall: {h.badge(report.verdict)} '
               f'<span class="muted">— the worst of the checks below; '
               f"{len(report.flags)} flag(s)</span></div>")
    flags = _flag_list(report.flags)
    lead = ("Each check is PASS, WARN or FAIL against the thresholds of the pipeline definition "
            "(INFO: not applicable). Flags below name the rule that fired and link to the frames "
            "concerned.")
    return lead, verdict + h.table(["check", "verdict", "finding"], rows, raw_html=True) + "<h3>Flags</h3>" + flags


def _flag_list(flags: Sequence[Flag]) -> str:
    """Warnings and failures in full; informational flags folded (``<details>``, no script)."""
    if not flags:
        return '<p class="muted">No flags.</p>'
    shown = "".join(_flag(f) for f in flags if f.severity != "info")
    info = [f for f in flags if f.severity == "info"]
    if info:
        shown += (f"<details><summary>{len(info)} informational flag(s): lost or re-sent messages "
                  f"the pipeline repaired</summary>{''.join(_flag(f) for f in info)}</details>")
    return shown


def _flag(flag: Flag) -> str:
    links = [h.link(frame_anchor(f.scene, f.frame), f"{f.scene} #{f.frame}") for f in flag.frames[:MAX_FLAG_LINKS]]
    more = len(flag.frames) - MAX_FLAG_LINKS
    if more > 0:
        links.append(f'… and {more} more in the {h.link("frames", "frames table")}')
    frames = f'<div class="frames">frames: {", ".join(links)}</div>' if links else ""
    scene = f"{h.esc(flag.scene)}: " if flag.scene else ""
    return (f'<div class="flag {h.esc(flag.severity)}">{h.badge(flag.severity)} <b>{h.esc(flag.kind)}</b> '
            f"— {scene}{h.esc(flag.message)} <span class=\"muted\">(rule: {h.esc(flag.threshold)})</span>"
            f"{frames}</div>")


# --------------------------------------------------------------------------------------------
# Inputs and clocks


def _inputs(inputs: Sequence[FileInputs]) -> tuple[str, str]:
    parts = []
    for f in inputs:
        rows = [[t.topic, t.msgtype, h.fmt_num(t.count), f"{t.rate_hz:.2f}", h.fmt_ms(t.median_period_ns),
                 format_stamp(t.start_ns) if t.count else "–", h.fmt_s(t.stop_ns - 1 - t.start_ns),
                 len(t.gaps), t.missing, t.duplicates]
                for t in f.topics]
        parts.append(f"<h3>{h.esc(f.scene)} <span class=\"muted\">{h.esc(f.path)} · "
                     f"{h.fmt_bytes(f.size_bytes)}</span></h3>")
        parts.append(h.table(["topic", "type", "messages", "rate (Hz)", "median period", "first stamp",
                              "span", "gaps", "missing (est.)", "duplicates"], rows,
                             numeric=[False, False, True, True, True, True, True, True, True, True]))
        if f.problems:
            parts.append("<p>Reader problems:</p>" + h.bullet_list(h.esc(p) for p in f.problems))
    lead = ("Messages per topic from the header stamps, as recorded (before any repair). A gap is "
            "an interval longer than <code>qa.gap_factor</code> median periods; <i>missing</i> "
            "estimates the messages the nominal rate would have put there; a duplicate repeats an "
            "earlier header stamp of its topic.")
    return lead, "".join(parts)


def _clocks(report: QAReport, figures: Mapping[str, bytes]) -> tuple[str, str]:
    rows = [_clock_row(c) for c in report.clocks]
    table = h.table(["scene", "topic", "median latency", "p5 – p95", "correction applied", "jumps",
                     "out of order", "duplicate stamps"], rows, raw_html=True,
                    numeric=[False, False, True, True, True, False, True, True])
    fig = _fig(figures, "clocks", "Latency (log time − header stamp) per message. A constant far "
               "from zero is a clock offset (corrected by alignment); a step is a clock jump "
               "(red lines). Dashed: <code>time.clock_offset_threshold_ms</code>.")
    lead = ("How each driver's header clock relates to the recorder's. Latency = log time − header "
            "stamp (the issue's <i>header − log</i> with the sign turned so that transport delay is "
            "positive).")
    return lead, table + fig


def _clock_row(c: TopicClock) -> list[str]:
    q = c.latency.quantiles
    correction = f"<b>{h.fmt_ms(c.offset_ns)}</b>" if c.corrected else "none"
    jumps = ", ".join(f"{h.fmt_ms(j.step_ns)} at t={format_stamp(j.stamp_ns)}" for j in c.jumps) or "none"
    return [h.esc(c.scene), h.esc(c.topic), h.fmt_ms(c.latency.median),
            f"{h.fmt_ms(q['q5'])} – {h.fmt_ms(q['q95'])}", correction, h.esc(jumps),
            str(c.non_monotonic), str(c.duplicates)]


# --------------------------------------------------------------------------------------------
# Alignment, drops, accumulation, targets


def _dist_row(name: str, d: Distribution, fmt: Callable[[float], str]) -> list[str]:
    q = d.quantiles
    return [name, h.fmt_num(d.count)] + [fmt(q[k]) for k in ("q0", "q5", "q50", "q95", "q100")]


_DIST_HEADER = ["quantity", "frames", "min", "p5", "median", "p95", "max"]
_DIST_NUMERIC = [False, True, True, True, True, True, True]


def _alignment(report: QAReport, figures: Mapping[str, bytes]) -> tuple[str, str]:
    a = report.alignment
    table = h.table(_DIST_HEADER, [
        _dist_row("t_sonar − t_rgb", a.sonar_residual_ns, h.fmt_ms),
        _dist_row("|t_sonar − t_rgb|", a.abs_sonar_residual_ns, h.fmt_ms),
        _dist_row("pose interpolation gap", a.pose_gap_ns, h.fmt_ms)], numeric=_DIST_NUMERIC)
    per_scene = h.table(["scene", "median |t_sonar − t_rgb|", "median pose gap"],
                        [[s, h.fmt_ms(v["abs_sonar_residual_median_ns"]), h.fmt_ms(v["pose_gap_median_ns"])]
                         for s, v in a.by_scene.items()], numeric=[False, True, True])
    lead = (f"Written frames only. Pairing tolerance {h.fmt_ms(a.sonar_tolerance_ns)} "
            f"(<code>time.sonar_tolerance_ms</code>); poses are not interpolated across gaps over "
            f"{h.fmt_ms(a.max_pose_gap_ns)} (<code>time.max_pose_gap_ms</code>).")
    return lead, table + per_scene + _fig(figures, "alignment", "Distributions of the residuals; "
                                          "red: the pipeline's limits.")


def _drops(report: QAReport, figures: Mapping[str, bytes]) -> tuple[str, str]:
    d = report.drops
    rows = [[reason, h.fmt_num(n), h.fmt_pct(n / d.frames if d.frames else float("nan"))]
            for reason, n in sorted(d.by_reason.items(), key=lambda kv: -kv[1])]
    table = h.table(["reason", "frames", "of all RGB frames"], rows, numeric=[False, True, True])
    lead = (f"{h.fmt_num(d.frames)} RGB frames: {h.fmt_num(d.written)} written, "
            f"{h.fmt_num(d.dropped)} dropped ({h.fmt_pct(d.drop_fraction)}). Dropped frames keep "
            "their row in <code>frames.parquet</code> with the reason.")
    return lead, table + _fig(figures, "drops", "Frames per scene: written and dropped by reason.")


def _accumulation(report: QAReport, figures: Mapping[str, bytes]) -> tuple[str, str]:
    a = report.accumulation
    table = h.table(_DIST_HEADER, [
        _dist_row("scans used", a.scans_used, h.fmt_num),
        _dist_row("points before subsampling", a.points_before, h.fmt_num),
        _dist_row("points ray cast", a.points_after, h.fmt_num),
        _dist_row("window (configured)", a.window_ns, h.fmt_ms),
        _dist_row("time covered by the used scans", a.used_span_ns, h.fmt_ms),
        _dist_row("farthest used scan from t_rgb", a.used_reach_ns, h.fmt_ms)], numeric=_DIST_NUMERIC)
    lead = (f"Per written target. Aim: {h.fmt_num(a.num_points)} points (<code>accumulate.num_points</code>); "
            f"{h.fmt_num(a.frames_below_warn)} frame(s) below <code>qa.min_points_warn</code> = "
            f"{h.fmt_num(a.min_points_warn)}. Scans are taken nearest in time first until there are "
            "enough points: the last two rows say how much of the window that actually used "
            "(reconstructed from the log's sonar stamps).")
    return lead, table + _fig(figures, "accumulation", "Scans and points per target.")


def _targets(report: QAReport, figures: Mapping[str, bytes]) -> tuple[str, str]:
    t = report.targets
    rows = [[scene, h.fmt_pct(f.occupied), h.fmt_pct(f.free), h.fmt_pct(f.unknown),
             f"{t.unknown_outliers[scene]:+.1f}" if scene in t.unknown_outliers else ""]
            for scene, f in t.by_scene.items()]
    rows.append(["<b>session</b>", h.fmt_pct(t.session.occupied), h.fmt_pct(t.session.free),
                 h.fmt_pct(t.session.unknown), ""])
    table = h.table(["scene", "occupied", "free", "unknown", "unknown outlier (z)"], rows,
                    raw_html=True, numeric=[False, True, True, True, True])
    r = t.recomputed
    lead = (f"{h.fmt_num(t.frames)} written targets; fractions of the polar-sector cells. Recomputed "
            f"from the grids: occupied {h.fmt_pct(r.occupied)}, free {h.fmt_pct(r.free)}, unknown "
            f"{h.fmt_pct(r.unknown)}. The camera sees {h.fmt_pct(t.visible_fraction)} of the sector, "
            f"and {h.fmt_pct(t.observed_visible_fraction)} of what it sees is observed by the sonar.")
    figs = (_fig(figures, "fractions", "Mean cell fractions per scene.")
            + _fig(figures, "heatmaps", "Per cell, the fraction of frames in which it is occupied, "
                   "observed (free or occupied) and camera-visible. Grey: outside the polar sector. "
                   "x forward (up), y left (left)."))
    return lead, table + figs


# --------------------------------------------------------------------------------------------
# Gallery, invariants, simulation, frames


def _gallery(gallery: Sequence[GalleryEntry]) -> tuple[str, str]:
    lead = ("Left: the RGB frame with the frame's accumulated sonar points projected through the "
            "camera model (colour = range): they should sit on the structures they hit; an offset "
            "means wrong extrinsics or intrinsics. Right: the target, with the 1 m grid, the polar "
            "sector, the camera-visible wedge and the near / mid / far bands.")
    figs = "".join(h.figure(e.png, e.caption, f"gallery {e.ref.scene} frame {e.ref.frame}",
                            gallery_anchor(e.ref.scene, e.ref.frame)) for e in gallery)
    empty = '<p class="muted">No gallery frames (no written frame, or qa.gallery_frames = 0).</p>'
    return lead, f'<div class="gallery">{figs or empty}</div>'


def _invariants(report: QAReport) -> tuple[str, str]:
    inv = report.invariants
    status = h.badge("pass" if inv.ok else "fail")
    checked = h.bullet_list(h.esc(c) for c in inv.checked)
    problems = h.bullet_list(h.esc(p) for p in inv.problems) if inv.problems else "<p>No violations.</p>"
    lead = "The checks <code>uscenes-tools validate</code> runs, on the same session."
    return lead, f"<p>{status} {len(inv.problems)} violation(s).</p>{problems}<h3>Checked</h3>{checked}"


def _simulation(report: QAReport) -> tuple[str, str]:
    sim = report.simulation
    if sim is None:
        return "Not a simulated session (no manifest with truth next to the raw logs).", ""
    agreement = h.table(
        ["scene", "frames", "IoU of occupied cells", "occupied precision", "free cells truly occupied"],
        [[a.scene, a.frames, h.fmt_pct(a.iou_occupied), h.fmt_pct(a.occupied_precision),
          h.fmt_pct(a.free_truly_occupied)] for a in sim.agreement],
        numeric=[False, True, True, True, True])
    faults = h.table(["scene", "fault", "topic", "injected", "found by QA", "tolerance", ""],
                     [[h.esc(f.scene), h.esc(f.fault), h.esc(f.topic), h.fmt_num(f.injected, 1),
                       h.fmt_num(f.found, 1), h.fmt_num(f.tolerance, 1), h.badge("pass" if f.found_ok else "fail")]
                      for f in sim.faults], raw_html=True, numeric=[False, False, False, True, True, True, False])
    lead = (f"Targets against the simulator's oracle occupancy (inside the polar sector), and the "
            f"faults it injected (<code>{h.esc(sim.manifest)}</code>) against what this report found.")
    return lead, "<h3>Agreement with the oracle</h3>" + agreement + "<h3>Injected faults</h3>" + faults


def _frames(report: QAReport, cols: FrameColumns, gallery: Sequence[GalleryEntry]) -> tuple[str, str]:
    flagged: dict[tuple[str, int], list[str]] = {}
    for flag in report.flags:
        for f in flag.frames:
            flagged.setdefault((f.scene, f.frame), []).append(flag.kind)
    in_gallery = {(e.ref.scene, e.ref.frame) for e in gallery}
    keys = [(str(s), int(i)) for s, i in zip(cols.scene, cols.frame_index, strict=True)]
    position = {k: n for n, k in enumerate(keys)}
    chosen = [k for k in keys if k in flagged] + [k for k in keys if k in in_gallery and k not in flagged]
    chosen = chosen[:MAX_TABLE_ROWS]
    rows = [_frame_row(cols, position[k], flagged.get(k, []), k in in_gallery) for k in chosen]
    table = h.table(["scene", "frame", "stamp", "status", "t_sonar − t_rgb", "pose gap", "scans",
                     "points", "unknown", "QA flags", "index flags", ""], rows, raw_html=True,
                    numeric=[False, True, False, False, True, True, True, True, True, False, False, False],
                    row_ids=[frame_anchor(*k) for k in chosen])
    lead = (f"The {len(chosen)} frame(s) that a flag names or the gallery shows (flagged first). "
            "Every RGB frame is in <code>frames.parquet</code>; <code>qa.json</code> lists each flag's frames.")
    return lead, table


def _frame_row(cols: FrameColumns, k: int, qa_flags: list[str], in_gallery: bool) -> list[str]:
    scene, frame = str(cols.scene[k]), int(cols.frame_index[k])
    status = "written" if cols.row[k] >= 0 else f"<b>dropped</b>: {h.esc(cols.drop_reason[k])}"
    gallery = h.link(gallery_anchor(scene, frame), "gallery") if in_gallery else ""
    return [h.esc(scene), str(frame), format_stamp(int(cols.stamp_ns[k])), status,
            h.fmt_ms(float(cols.sonar_residual_ns[k])), h.fmt_ms(float(cols.pose_gap_ns[k])),
            str(int(cols.scans_used[k])), h.fmt_num(float(cols.points_after[k])),
            h.fmt_pct(float(cols.frac_unknown[k])), h.esc(", ".join(dict.fromkeys(qa_flags))),
            h.esc(", ".join(cols.flags[k])), gallery]


def _fig(figures: Mapping[str, bytes], name: str, caption: str) -> str:
    png = figures.get(name)
    return h.figure(png, caption, name) if png else ""
