"""Compare two builds of the same sessions array by array: which arrays differ, in how many
cells, and where (for ``visible``: whether the changed cells lie on the camera wedge's edge).

A developer check for changes that must keep the bytes, or change them in a known way:

    python benchmarks/compare_stores.py OLD_TARGETS_ROOT NEW_TARGETS_ROOT [--session 4]

Reads targets.zarr with zarr itself (any array the format has, whatever the reader exposes);
frames.parquet is compared without its schema metadata.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import zarr
from scipy import ndimage


def _edge_cells(mask: np.ndarray) -> np.ndarray:
    """(N, X, Y) bool: cells of the mask next to a cell outside it, or outside next to inside."""
    edge = np.zeros_like(mask)
    for i, frame in enumerate(mask):
        grown = ndimage.binary_dilation(frame)
        shrunk = ndimage.binary_erosion(frame)
        edge[i] = grown & ~shrunk
    return edge


def compare_session(old: Path, new: Path) -> list[str]:
    a, b = zarr.open_group(old / "targets.zarr", mode="r"), zarr.open_group(new / "targets.zarr", mode="r")
    lines = []
    old_index, new_index = pq.read_table(old / "frames.parquet"), pq.read_table(new / "frames.parquet")
    if old_index.replace_schema_metadata() != new_index.replace_schema_metadata():
        lines.append("frames.parquet differs")
    for name in sorted(set(a.array_keys()) | set(b.array_keys())):
        if name not in a or name not in b:
            lines.append(f"{name}: only in {'new' if name in b else 'old'}")
            continue
        x, y = a[name][...], b[name][...]
        if x.shape != y.shape:
            lines.append(f"{name}: shape {x.shape} -> {y.shape}")
            continue
        changed = x != y
        if not changed.any():
            continue
        line = f"{name}: {int(changed.sum()):,} of {changed.size:,} values differ in {int(changed.reshape(len(x), -1).any(1).sum())} frames"
        if name == "visible":
            on_edge = changed & (_edge_cells(x.astype(bool)) | _edge_cells(y.astype(bool)))
            line += (f"; {int(on_edge.sum()):,} of them on the wedge's edge; visible cells {int(x.sum()):,} -> "
                     f"{int(y.sum()):,} ({int((y & ~x).sum()):,} gained, {int((x & ~y).sum()):,} lost)")
        lines.append(line)
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("old", type=Path)
    parser.add_argument("new", type=Path)
    parser.add_argument("--session", action="append", help="session number(s); default: every session_NN of OLD")
    args = parser.parse_args()
    names = [f"session_{int(s):02d}" for s in args.session] if args.session else sorted(
        p.name for p in args.old.glob("session_*") if (p / "_SUCCESS").exists())
    for name in names:
        lines = compare_session(args.old / name, args.new / name)
        print(f"{name}: " + ("identical" if not lines else "\n  ".join(["", *lines])))


if __name__ == "__main__":
    main()
