"""How real a sonar source looks: the realism statistics of ``uscenes_tools.sonar_stats``
side by side for every source given (one column each), and the range-image picture.

    python benchmarks/sonar_realism.py tests/data/real/ship_short.sonar /tmp/sim/session_04/scene_000.mcap
    python benchmarks/sonar_realism.py tests/data/real/ship_short.sonar sim:hull --figure docs/img/sonar_realism.png

``sim:hull`` (or ``sim:hull:SEED``) is no file: it simulates 4 s of the sonar in front of a
ship hull at the real recording's ranges (``uscenes_tools.sim.sonar_scene``), the scene the
realism tests use.

The first source is the reference: every other column is marked ``ok`` where it lies within
+-25 % of the reference's value or within the reference scans' own spread (whichever is
wider), ``--`` where not. A log's sonar topic comes from ``--pipeline`` (default: the
native definition for a .sonar file, ``uscenes`` otherwise).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from uscenes_tools.config import PipelineConfig, load_pipeline
from uscenes_tools.sonar_stats import (
    RangeImages,
    Statistic,
    read_range_images,
    sonar_stats,
    to_range_images,
    tolerance,
    within_tolerance,
)


def format_table(names: list[str], stats: list[list[Statistic]]) -> str:
    """Markdown table: statistic | source 1 (reference) | tolerance | source 2 ... (ok / --)."""
    header = ["statistic", names[0], "tolerance", *names[1:]]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row, reference in enumerate(stats[0]):
        lo, hi = tolerance(reference)
        cells = [f"{reference.name}{f' ({reference.unit})' if reference.unit else ''}",
                 _value(reference), f"{lo:.3g}-{hi:.3g}"]
        for other in stats[1:]:
            sim = other[row]
            cells.append(f"{_value(sim)} {'ok' if within_tolerance(reference, sim) else '--'}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _value(stat: Statistic) -> str:
    if not np.isfinite(stat.value):
        return "n/a"
    spread = f" ({stat.low:.3g}-{stat.high:.3g})" if np.isfinite(stat.low) else ""
    return f"{stat.value:.3g}{spread}"


def draw(names: list[str], images: list[RangeImages], path: Path) -> None:
    """Per source: range, return fraction over scans, scan-to-scan difference, intensity."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, len(images), figsize=(5.2 * len(images), 7.2), squeeze=False)
    for col, (name, im) in enumerate(zip(names, images, strict=True)):
        first, second = im.ranges[0], im.ranges[min(1, len(im.ranges) - 1)]
        both = (first > 0) & (second > 0)
        panels = [
            (np.where(first > 0, first, np.nan), "viridis", (0.0, 10.0), "range (m)"),
            (im.valid.mean(axis=0), "magma", (0.0, 1.0), "return fraction over scans"),
            (np.where(both, second - first, np.nan), "RdBu_r", (-0.5, 0.5),
             "range change, scan 2 - scan 1 (m)"),
            (im.intensity[0], "cividis", (0.0, 170.0), "intensity"),
        ]
        for row, (data, cmap, (lo, hi), label) in enumerate(panels):
            ax = axes[row, col]
            shown = ax.imshow(data, cmap=cmap, vmin=lo, vmax=hi, aspect="auto",
                              interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{name}: {label}" if row == 0 else label, fontsize=8)
            fig.colorbar(shown, ax=ax, fraction=0.03, pad=0.01)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _read(source: Path, cfg: PipelineConfig | None) -> RangeImages:
    """A log's range images, or those of the simulated hull scene for ``sim:hull[:SEED]``."""
    name = str(source)
    if name.startswith("sim:hull"):
        from uscenes_tools.sim.sonar_scene import hull_scans

        seed = int(name.split(":")[2]) if name.count(":") == 2 else 0
        return to_range_images(hull_scans(seed))
    return read_range_images(source, None if source.suffix == ".sonar" else cfg)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split("\n\n", 1)[1])
    parser.add_argument("sources", nargs="+", type=Path,
                        help="sonar sources: .sonar, .mcap, rosbag2 directory, .bag or sim:hull[:SEED]; "
                             "the first is the reference")
    parser.add_argument("--label", action="append", default=[],
                        help="column name of each source, in order (default: the file name)")
    parser.add_argument("--pipeline", default=None,
                        help="pipeline definition naming the sonar topic of the logs")
    parser.add_argument("--figure", type=Path, default=None,
                        help="write the range-image picture of every source here (PNG)")
    args = parser.parse_args()
    cfg = load_pipeline(args.pipeline) if args.pipeline else None
    names = [*args.label, *(p.name for p in args.sources[len(args.label):])]
    images = [_read(p, cfg) for p in args.sources]
    for name, im in zip(names, images, strict=True):
        print(f"{name}: {len(im.ranges)} scans")
    print(format_table(names, [sonar_stats(im) for im in images]))
    if args.figure is not None:
        draw(names, images, args.figure)
        print(f"figure: {args.figure}")


if __name__ == "__main__":
    main()
