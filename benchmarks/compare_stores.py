"""Compare two builds of the same sessions array by array: which arrays differ, in how many
cells, and where (for ``visible``: whether the changed cells lie on the camera wedge's edge).

A developer check for changes that must keep the bytes, or change them in a known way:

    python benchmarks/compare_stores.py OLD_TARGETS_ROOT NEW_TARGETS_ROOT [--session 4]

Reads targets.zarr with zarr itself (any array the format has, whatever the reader exposes);
frames.parquet is compared without its schema metadata; the group attributes are compared
except ``provenance.command`` (the command line differs between builds of the same data:
``--ignore-attr`` names others, dotted, or none with ``--ignore-attr ''``), and so is each
array's metadata (shape, chunks and shards, codecs, dimension names).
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


DEFAULT_IGNORED = ("provenance.command",)


def _without(attrs: dict, dotted: str) -> dict:
    """``attrs`` without the key ``dotted`` (``provenance.command``), copied where it changes."""
    head, _, rest = dotted.partition(".")
    if head not in attrs:
        return attrs
    if not rest:
        return {k: v for k, v in attrs.items() if k != head}
    if not isinstance(attrs[head], dict):
        return attrs
    return {**attrs, head: _without(attrs[head], rest)}


def attrs_differences(a: dict, b: dict, ignored: tuple[str, ...] = DEFAULT_IGNORED) -> list[str]:
    for dotted in filter(None, ignored):
        a, b = _without(a, dotted), _without(b, dotted)
    return [f"attrs.{k} differs" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def compare_session(old: Path, new: Path, ignored: tuple[str, ...] = DEFAULT_IGNORED) -> list[str]:
    a, b = zarr.open_group(old / "targets.zarr", mode="r"), zarr.open_group(new / "targets.zarr", mode="r")
    lines = attrs_differences(dict(a.attrs), dict(b.attrs), ignored)
    old_index, new_index = pq.read_table(old / "frames.parquet"), pq.read_table(new / "frames.parquet")
    if old_index.replace_schema_metadata() != new_index.replace_schema_metadata():
        lines.append("frames.parquet differs")
    for name in sorted(set(a.array_keys()) | set(b.array_keys())):
        if name not in a or name not in b:
            lines.append(f"{name}: only in {'new' if name in b else 'old'}")
            continue
        meta_a, meta_b = (dict(g[name].metadata.to_dict(), attributes=None) for g in (a, b))
        if meta_a != meta_b:
            lines.append(f"{name}: array metadata differs")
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
    parser.add_argument("--ignore-attr", action="append", metavar="KEY",
                        help=f"a dotted group attribute not compared (default: {', '.join(DEFAULT_IGNORED)})")
    args = parser.parse_args()
    ignored = tuple(args.ignore_attr) if args.ignore_attr is not None else DEFAULT_IGNORED
    names = [f"session_{int(s):02d}" for s in args.session] if args.session else sorted(
        p.name for p in args.old.glob("session_*") if (p / "_SUCCESS").exists())
    for name in names:
        lines = compare_session(args.old / name, args.new / name, ignored)
        print(f"{name}: " + ("identical" if not lines else "\n  ".join(["", *lines])))
    if any(ignored):
        print(f"(attributes compared except {', '.join(ignored)})")


if __name__ == "__main__":
    main()
