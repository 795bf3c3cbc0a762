"""QA speed: the stages of ``uscenes-tools qa`` and ``export-mcap`` on a simulated session.

Run: ``python benchmarks/bench_qa.py [--seconds 8] [--scenes 2] [--data DIR] [--screenshot PNG]``

Simulates session 4 (``--scenes`` scenes of ``--seconds`` s, 640 x 360, 1.5 s sonar clock
offset) into ``--data`` (kept and reused when it exists), builds the targets, then times:

1. raw-log pass (``read_scene``: every message's header stamp, inputs and clocks), in
   messages/s and MB/s;
2. grid statistics streamed shard by shard (``grid_sums``), in frames/s;
3. ``validate_session``; the simulator comparison (oracle on ``qa.oracle_frames`` frames per
   scene); the figures; the gallery (re-read, re-align, re-accumulate, draw) per picture;
4. ``run_qa`` end to end;
5. ``export_scene`` of one scene, with and without re-accumulated points, in frames/s.

``--screenshot PNG`` also renders the report in headless Chromium and writes the top of the
page (summary, flags, inputs) to PNG: the picture in docs/qa.md.
"""

from __future__ import annotations

import argparse
import io
import tempfile
import time
from pathlib import Path

from uscenes_tools.build import build_session
from uscenes_tools.config import load_pipeline
from uscenes_tools.qa import report as qa
from uscenes_tools.qa.export import export_scene
from uscenes_tools.qa.findings import FrameColumns
from uscenes_tools.qa.inputs import scene_logs
from uscenes_tools.sim.params import SynthParams
from uscenes_tools.sim.synth import synthesize
from uscenes_tools.store import TargetsReader, session_pipeline
from uscenes_tools.validate import validate_session


def timed(label: str, fn, *args, **kwargs):
    start = time.perf_counter()
    value = fn(*args, **kwargs)
    seconds = time.perf_counter() - start
    print(f"{label:48s} {seconds:8.2f} s")
    return value, seconds


def prepare(data: Path, scenes: int, seconds: float) -> Path:
    """Simulated raw logs and built targets under ``data`` (reused when present)."""
    params = SynthParams(sessions=(4,), scenes_per_session=scenes, seconds=seconds,
                         sonar_clock_offset_s=1.5)
    if not (data / "raw" / "manifest.json").is_file():
        timed("synth", synthesize, data / "raw", params, progress=False)
    timed("build-targets", build_session, 4, data / "raw", data / "targets", load_pipeline())
    return data / "targets" / "session_04"


def bench(session_dir: Path, screenshot: Path | None) -> None:
    reader = TargetsReader(session_dir)
    cfg = session_pipeline(reader)
    cols = FrameColumns.from_table(reader.index_all)
    logs = scene_logs(reader.attrs, None)
    size_mb = sum(s.path.stat().st_size for s in logs) / 1e6
    evidence, t_inputs = timed("raw-log pass (inputs, clocks)", lambda: [qa.read_scene(s, cfg) for s in logs])
    messages = sum(t.count for e in evidence for t in e.inputs.topics)
    print(f"{'':48s} {messages / t_inputs:8.0f} messages/s, {size_mb / t_inputs:.1f} MB/s "
          f"({messages} messages, {size_mb:.1f} MB)")
    _sums, t_grid = timed("grid statistics (shard by shard)", qa.grid_sums, reader)
    print(f"{'':48s} {len(reader) / t_grid:8.0f} frames/s ({len(reader)} frames)")
    timed("validate_session", validate_session, session_dir)
    timed(f"simulator comparison ({cfg.qa.oracle_frames} frames/scene)",
          qa.simulation_findings, reader, cols, evidence, logs, cfg)
    picks = qa.choose_gallery(cols, cfg.qa.gallery_frames)
    _entries, t_gallery = timed(f"gallery ({len(picks)} pictures)", qa.gallery_entries, reader, logs, picks, cfg)
    print(f"{'':48s} {t_gallery / max(len(picks), 1):8.2f} s/picture")
    result, t_all = timed("run_qa end to end", qa.run_qa, session_dir)
    print(f"{'':48s} {len(cols) / t_all:8.1f} RGB frames/s")
    with tempfile.TemporaryDirectory() as tmp:
        n = int((reader.scene_index == 0).sum())
        _s, t_points = timed("export-mcap one scene, with points", export_scene, session_dir,
                             reader.scenes[0], Path(tmp) / "a.mcap")
        _s, t_plain = timed("export-mcap one scene, --no-points", export_scene, session_dir,
                            reader.scenes[0], Path(tmp) / "b.mcap", with_points=False)
        print(f"{'':48s} {n / t_points:8.1f} / {n / t_plain:.1f} frames/s")
    if screenshot is not None:
        write_screenshot(result.html_path, screenshot)


def write_screenshot(html_path: Path, out: Path, height_px: int = 1700) -> None:
    """The top of the report (summary, flags, inputs) as PNG, via headless Chromium."""
    from PIL import Image

    from uscenes_tools.qa.browser import check_page

    page = check_page(html_path)
    image = Image.open(io.BytesIO(page.screenshot_png))
    out.parent.mkdir(parents=True, exist_ok=True)
    image.crop((0, 0, image.width, min(height_px, image.height))).save(out, optimize=True)
    print(f"screenshot: {out} ({page.num_images} images, {len(page.broken_images)} broken)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--scenes", type=int, default=2)
    parser.add_argument("--data", type=Path, default=Path(tempfile.gettempdir()) / "uscenes-bench-qa")
    parser.add_argument("--screenshot", type=Path, default=None)
    args = parser.parse_args()
    bench(prepare(args.data, args.scenes, args.seconds), args.screenshot)


if __name__ == "__main__":
    main()
