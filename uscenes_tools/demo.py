"""``uscenes-tools demo``: the newcomer's path, end to end on simulated sample data.

1. ``synth``: all seven sessions of realistic raw logs into ``ROOT/raw`` (skipped when complete);
2. ``build-targets --session all``: Zarr shards + Parquet index into ``ROOT/targets``;
3. ``validate`` and ``qa`` on the held-out test session 4, printing where the report is.

Every step resumes: a second run re-uses what the first one finished. The defaults make a few
thousand RGB frames, enough for ``aquabev train --config tiny``.
"""

from __future__ import annotations

import os
from pathlib import Path

import click

from .sessions import parse_sessions, session_dirname


@click.command("demo")
@click.option("--root", type=click.Path(path_type=Path), default=Path("data"), show_default=True,
              help="Writes ROOT/raw (logs) and ROOT/targets (shards, QA).")
@click.option("--sessions", "session_spec", default="all", show_default=True,
              help="Sessions to simulate and build: 4, 2,3,5-8 or all.")
@click.option("--scenes-per-session", type=click.IntRange(min=1), default=2, show_default=True)
@click.option("--seconds", type=click.FloatRange(min=1.0), default=30.0, show_default=True,
              help="Length of each simulated scene.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--workers", type=click.IntRange(min=1), default=min(2, os.cpu_count() or 1),
              show_default=True, help="Parallel scenes in synth and build-targets.")
@click.option("--qa-session", type=int, default=4, show_default=True,
              help="Session that gets the QA report (the held-out test session).")
@click.option("-v", "--verbose", is_flag=True,
              help="List every drop reason, clock note and warning under each session's line "
                   "(by default they are counted on it: the simulator injects them on purpose, "
                   "and the QA report lists them).")
@click.pass_context
def demo_command(ctx: click.Context, root: Path, session_spec: str, scenes_per_session: int,
                 seconds: float, seed: int, workers: int, qa_session: int, verbose: bool) -> None:
    """Synthesise sample data and run the main jobs on it (synth, build-targets, validate, qa)."""
    from .build import build_targets_command
    from .qa.report import qa_command
    from .sim.manifest import fault_summary, read_manifest
    from .sim.synth import synth_command
    from .validate import validate_command

    sessions = parse_sessions(session_spec)
    spec = ",".join(map(str, sessions))
    raw, targets = root / "raw", root / "targets"
    _step(f"1/4 synth: sessions {spec} -> {raw}")
    ctx.invoke(synth_command, out=raw, sessions=sessions, scenes_per_session=scenes_per_session,
               seconds=seconds, seed=seed, workers=workers)
    _step(f"2/4 build-targets: sessions {spec} -> {targets}")
    ctx.invoke(build_targets_command, session_spec=spec, raw_root=raw, out_root=targets,
               workers=workers, brief=not verbose)
    click.echo(fault_summary(read_manifest(raw), sessions))
    if qa_session not in sessions:
        click.echo(f"(session {qa_session} not built: no validate/qa step)")
        return
    session_dir = targets / session_dirname(qa_session)
    _step(f"3/4 validate {session_dir}")
    ctx.invoke(validate_command, session_dir=session_dir)
    _step(f"4/4 qa: session {qa_session}")
    ctx.invoke(qa_command, session_spec=str(qa_session), raw_root=raw, out_root=targets)
    click.echo("\nNext: aquabev train --shards "
               f"{targets} --config tiny_pretrained --out runs/tiny_pretrained   (README, \"Training AquaBEV\")")


def _step(text: str) -> None:
    click.secho(f"\n== {text}", bold=True)
