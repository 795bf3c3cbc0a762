"""Flags (what to look at, with the frames concerned) and the verdict of each check.

Every rule names the pipeline key its threshold comes from, so a reader of the report knows
what fired and how to tune it. Flags are grouped per scene, so that the frames a flag links
to are the frames of one scene.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..config import PipelineConfig
from ..errors import format_stamp
from .findings import (
    MS_PER_NS,
    AccumulationFindings,
    AlignmentFindings,
    Check,
    DropFindings,
    FileInputs,
    Flag,
    FrameColumns,
    InvariantFindings,
    SimulationFindings,
    TargetFindings,
    TopicClock,
    TopicTiming,
    worst,
)

MS = 1_000_000


def _per_scene(kind: str, severity: str, cols: FrameColumns, mask: np.ndarray, message: str,
               threshold: str) -> list[Flag]:
    """One flag per scene with frames in ``mask``; ``message`` may use ``{n}``."""
    flags = []
    for scene in cols.scenes():
        m = mask & (cols.scene == scene)
        n = int(np.count_nonzero(m))
        if n:
            flags.append(Flag(kind, severity, scene, message.format(n=n), threshold, cols.refs(m)))
    return flags


def point_flags(cols: FrameColumns, cfg: PipelineConfig) -> list[Flag]:
    limit = cfg.qa.min_points_warn
    mask = cols.written & (cols.points_after < limit)
    return _per_scene("too_few_points", "warn", cols, mask,
                      "{n} written target(s) ray cast from fewer than " f"{limit:,} points",
                      f"points ray cast < qa.min_points_warn = {limit}")


def pose_gap_flags(cols: FrameColumns, cfg: PipelineConfig) -> list[Flag]:
    limit_ns = cfg.qa.max_pose_gap_warn_ms * MS
    gap = np.nan_to_num(cols.pose_gap_ns, nan=0.0)
    written = cols.written & (gap > limit_ns)
    dropped = cols.drop_reason == "pose_gap"
    return (_per_scene("pose_gap", "warn", cols, written,
                       "{n} written frame(s) with the pose interpolated across a gap over "
                       f"{cfg.qa.max_pose_gap_warn_ms} ms",
                       f"pose gap > qa.max_pose_gap_warn_ms = {cfg.qa.max_pose_gap_warn_ms} ms")
            + _per_scene("pose_gap", "warn", cols, dropped,
                         "{n} frame(s) dropped: no pose within "
                         f"time.max_pose_gap_ms = {cfg.time.max_pose_gap_ms} ms",
                         f"pose gap > time.max_pose_gap_ms = {cfg.time.max_pose_gap_ms} ms"))


def build_corrections(cols: FrameColumns) -> set[tuple[str, str]]:
    """(scene, topic) pairs whose stamps the build corrected (index flag ``clock_corrected:``)."""
    prefix = "clock_corrected:"
    return {(str(scene), flag[len(prefix):]) for scene, flags in zip(cols.scene, cols.flags, strict=True)
            for flag in flags if flag.startswith(prefix)}


def clock_flags(clocks: Sequence[TopicClock], cols: FrameColumns, cfg: PipelineConfig) -> list[Flag]:
    """Clock offsets (corrected, but worth knowing) and jumps, with the frames around a jump.

    QA recomputes the corrections from the raw log; where the build's index says otherwise
    (``clock_corrected:<topic>`` flags), the targets were built on other stamps than QA sees.
    """
    flags = []
    before, after = cfg.time.window_before_ms * MS, cfg.time.window_after_ms * MS
    built = build_corrections(cols)
    for c in clocks:
        if c.corrected != ((c.scene, c.topic) in built) and np.any(cols.written & (cols.scene == c.scene)):
            flags.append(Flag(
                "clock_correction_mismatch", "fail", c.scene,
                f"{c.topic}: QA {'finds' if c.corrected else 'does not find'} a clock offset, the "
                f"build {'did not correct' if c.corrected else 'corrected'} one",
                "clocks.clock_report on the raw log = index flags clock_corrected:<topic>"))
        if c.corrected:
            flags.append(Flag(
                "clock_offset", "warn", c.scene,
                f"{c.topic}: median latency {c.latency.median * MS_PER_NS:.0f} ms; header stamps "
                f"shifted by {c.offset_ns * MS_PER_NS:+.0f} ms before alignment",
                f"|median latency| > time.clock_offset_threshold_ms = {cfg.time.clock_offset_threshold_ms} ms"))
        for jump in c.jumps:
            # The frames whose accumulation window holds the jump use scans from both sides.
            near = ((cols.scene == c.scene) & (cols.stamp_ns - before <= jump.stamp_ns)
                    & (jump.stamp_ns < cols.stamp_ns + after))
            flags.append(Flag(
                "clock_jump", "warn", c.scene,
                f"{c.topic}: latency stepped by {jump.step_ns * MS_PER_NS:+.0f} ms at "
                f"t={format_stamp(jump.stamp_ns)}",
                f"|step| > qa.clock_jump_ms = {cfg.qa.clock_jump_ms} ms", cols.refs(near)))
    return flags


def input_flags(inputs: Sequence[FileInputs], cols: FrameColumns, cfg: PipelineConfig) -> list[Flag]:
    """Gaps (frames inside or bracketing them) and duplicated messages, per topic.

    A few lost or re-sent messages are normal on a field rig (the pipeline repairs them):
    such flags are ``info``; a topic missing more than ``qa.max_drop_fraction_warn`` of its
    messages is ``warn``.
    """
    flags = []
    for f in inputs:
        scene = cols.scene == f.scene
        for t in f.topics:
            if t.gaps:
                flags.append(_gap_flag(f.scene, t, scene, cols, cfg))
            if t.duplicates:
                dup = scene & (cols.drop_reason == "duplicate_frame")
                if t.topic != cfg.topics.image:  # only images have rows in the index
                    dup = np.zeros(len(cols), dtype=bool)
                flags.append(Flag("duplicate_messages", "info", f.scene,
                                  f"{t.topic}: {t.duplicates} message(s) repeat an earlier header stamp",
                                  "same header stamp twice", cols.refs(dup)))
    return flags


def _gap_flag(scene: str, t: TopicTiming, in_scene: np.ndarray, cols: FrameColumns,
              cfg: PipelineConfig) -> Flag:
    inside = np.zeros(len(cols), dtype=bool)
    for g in t.gaps:
        inside |= in_scene & (cols.stamp_ns >= g.start_ns) & (cols.stamp_ns <= g.stop_ns)
    missing_fraction = t.missing / (t.count + t.missing)
    severity = "warn" if missing_fraction > cfg.qa.max_drop_fraction_warn else "info"
    return Flag("message_gap", severity, scene,
                f"{t.topic}: {len(t.gaps)} gap(s), about {t.missing} message(s) missing "
                f"({100 * missing_fraction:.1f} %)",
                f"interval > qa.gap_factor = {cfg.qa.gap_factor} x median period; warn above "
                f"qa.max_drop_fraction_warn = {cfg.qa.max_drop_fraction_warn}", cols.refs(inside))


def drop_flags(drops: DropFindings, cols: FrameColumns, cfg: PipelineConfig) -> list[Flag]:
    flags = []
    for scene, counts in drops.by_scene.items():
        total = sum(counts.values())
        dropped = total - counts.get("written", 0)
        if total and dropped / total > cfg.qa.max_drop_fraction_warn:
            severity = "fail" if dropped / total > cfg.qa.max_drop_fraction_fail else "warn"
            reasons = ", ".join(f"{r} {n}" for r, n in counts.items() if r != "written")
            mask = (cols.scene == scene) & ~cols.written
            flags.append(Flag("dropped_frames", severity, scene,
                              f"{dropped} of {total} frames dropped ({reasons})",
                              f"dropped fraction > qa.max_drop_fraction_warn = {cfg.qa.max_drop_fraction_warn}",
                              cols.refs(mask)))
    return flags


def unknown_flags(targets: TargetFindings, cols: FrameColumns, cfg: PipelineConfig,
                  max_frames: int = 50) -> list[Flag]:
    """Scenes whose unknown fraction is an outlier; links to their most-unknown frames."""
    flags = []
    for scene, z in targets.unknown_outliers.items():
        m = cols.written & (cols.scene == scene)
        order = np.flatnonzero(m)[np.argsort(-cols.frac_unknown[m], kind="stable")][:max_frames]
        chosen = np.zeros(len(cols), dtype=bool)
        chosen[order] = True
        frac = targets.by_scene[scene].unknown
        flags.append(Flag("unknown_fraction", "warn", scene,
                          f"unknown fraction {100 * frac:.1f} % is {z:+.1f} robust sigmas from the "
                          "session's median",
                          f"|z| > qa.unknown_fraction_z = {cfg.qa.unknown_fraction_z}", cols.refs(chosen)))
    return flags


def invariant_flags(inv: InvariantFindings) -> list[Flag]:
    return [Flag("invariant", "fail", "", p, "uscenes-tools validate") for p in inv.problems]


def simulation_flags(sim: SimulationFindings | None, cfg: PipelineConfig) -> list[Flag]:
    if sim is None:
        return []
    flags = [Flag("fault_not_found", "fail", f.scene,
                  f"injected {f.fault} on {f.topic}: {f.injected:g}, QA found {f.found:g}",
                  f"|found - injected| <= {f.tolerance:g}") for f in sim.faults if not f.found_ok]
    flags += [Flag("oracle_disagreement", "warn", a.scene,
                   f"IoU of occupied cells with the oracle {100 * a.iou_occupied:.1f} %",
                   f"IoU < qa.min_oracle_iou = {cfg.qa.min_oracle_iou}")
              for a in sim.agreement if a.iou_occupied < cfg.qa.min_oracle_iou]
    return flags


# --------------------------------------------------------------------------------------------
# Checks (the summary table)


def _severity(flags: Sequence[Flag], kinds: Sequence[str]) -> str:
    return worst([f.severity for f in flags if f.kind in kinds])


def checks(flags: Sequence[Flag], inputs: Sequence[FileInputs], alignment: AlignmentFindings,
           drops: DropFindings, accumulation: AccumulationFindings, targets: TargetFindings,
           invariants: InvariantFindings, sim: SimulationFindings | None,
           cfg: PipelineConfig) -> tuple[Check, ...]:
    return (
        _inputs_check(flags, inputs, cfg),
        _clocks_check(flags),
        _alignment_check(flags, alignment, cfg),
        _drops_check(flags, drops),
        _accumulation_check(accumulation),
        _targets_check(flags, targets),
        Check("invariants", "pass" if invariants.ok else "fail",
              f"{len(invariants.checked)} check(s), {len(invariants.problems)} violation(s)", "invariants"),
        _simulation_check(flags, sim),
    )


# A statistic of no frame is NaN; a check with nothing to measure says so and does not pass.
_NOTHING_WRITTEN = "no written frame to measure"


def _alignment_check(flags: Sequence[Flag], alignment: AlignmentFindings, cfg: PipelineConfig) -> Check:
    if alignment.abs_sonar_residual_ns.count == 0:
        return Check("alignment", "fail", _NOTHING_WRITTEN, "alignment")
    return Check("alignment", _severity(flags, ["pose_gap"]),
                 f"median |t_sonar − t_rgb| {alignment.abs_sonar_residual_ns.median * MS_PER_NS:.1f} ms "
                 f"(tolerance {cfg.time.sonar_tolerance_ms} ms); median pose gap "
                 f"{_or_none(alignment.pose_gap_ns.median * MS_PER_NS, '.1f')} ms", "alignment")


def _accumulation_check(accumulation: AccumulationFindings) -> Check:
    if accumulation.points_after.count == 0:
        return Check("accumulation", "fail", _NOTHING_WRITTEN, "accumulation")
    return Check("accumulation", "warn" if accumulation.frames_below_warn else "pass",
                 f"median {accumulation.points_after.median:,.0f} points from "
                 f"{_or_none(accumulation.scans_used.median, '.0f')} scans; {accumulation.frames_below_warn} "
                 f"target(s) below {accumulation.min_points_warn:,}", "accumulation")


def _or_none(value: float, spec: str) -> str:
    return format(value, spec) if np.isfinite(value) else "none"


def _inputs_check(flags: Sequence[Flag], inputs: Sequence[FileInputs], cfg: PipelineConfig) -> Check:
    required = (cfg.topics.image, cfg.topics.sonar, cfg.topics.pose)
    missing = [f"{f.scene}: {topic}" for f in inputs for topic in required
               if not any(t.topic == topic and t.count for t in f.topics)]
    gaps = sum(len(t.gaps) for f in inputs for t in f.topics)
    dups = sum(t.duplicates for f in inputs for t in f.topics)
    problems = sum(len(f.problems) for f in inputs)
    verdict = "fail" if missing or not inputs else worst(
        [_severity(flags, ["message_gap", "duplicate_messages"]), "warn" if problems else "pass"])
    summary = (f"{len(inputs)} log file(s); {gaps} gap(s), {dups} duplicate message(s), "
               f"{problems} reader problem(s) (messages skipped or not decoded, counts short)")
    if missing:
        summary += "; no messages on " + ", ".join(missing)
    return Check("inputs", verdict, summary, "inputs")


def _clocks_check(flags: Sequence[Flag]) -> Check:
    offsets = sum(f.kind == "clock_offset" for f in flags)
    jumps = sum(f.kind == "clock_jump" for f in flags)
    return Check("clocks", _severity(flags, ["clock_offset", "clock_jump", "clock_correction_mismatch"]),
                 f"{offsets} topic clock offset(s) corrected, {jumps} jump(s)", "clocks")


def _drops_check(flags: Sequence[Flag], drops: DropFindings) -> Check:
    verdict = "fail" if drops.written == 0 else _severity(flags, ["dropped_frames"])
    if drops.frames == 0:
        return Check("dropped frames", verdict, "no RGB frame in the index", "drops")
    top = ", ".join(f"{r} {n}" for r, n in sorted(drops.by_reason.items(), key=lambda kv: -kv[1]))
    return Check("dropped frames", verdict,
                 f"{drops.dropped} of {drops.frames} RGB frames dropped"
                 f" ({100 * drops.drop_fraction:.1f} %){': ' + top if top else ''}", "drops")


def _targets_check(flags: Sequence[Flag], targets: TargetFindings) -> Check:
    s = targets.session
    if targets.frames == 0:
        return Check("targets", "fail", "no written frame", "targets")
    summary = (f"occupied {100 * s.occupied:.1f} %, free {100 * s.free:.1f} %, unknown "
               f"{100 * s.unknown:.1f} % of the sector; {len(targets.unknown_outliers)} outlier scene(s)")
    mismatch = abs(targets.recomputed.unknown - s.unknown) > 1e-3 if targets.frames else False
    if mismatch:
        summary += "; the index's fractions do not match the grids"
    verdict = "fail" if targets.frames == 0 or mismatch else _severity(flags, ["unknown_fraction"])
    return Check("targets", verdict, summary, "targets")


def _simulation_check(flags: Sequence[Flag], sim: SimulationFindings | None) -> Check:
    if sim is None:
        return Check("simulator truth", "info", "not a simulated session", "simulation")
    found = sum(f.found_ok for f in sim.faults)
    ious = [a.iou_occupied for a in sim.agreement if np.isfinite(a.iou_occupied)]
    verdict = _severity(flags, ["fault_not_found", "oracle_disagreement"])
    iou = f"{100 * float(np.mean(ious)):.1f} %" if ious else "not measured (no frame compared)"
    return Check("simulator truth", verdict,
                 f"{found} of {len(sim.faults)} injected fault(s) found; IoU with the oracle {iou}", "simulation")
