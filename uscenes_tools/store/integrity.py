"""Integrity of a store: the shard files its shapes imply, and the manifest of ``_SUCCESS``."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from ..files import sha256_of
from .layout import INDEX_NAME, SUCCESS_NAME, ZARR_NAME


@dataclass(frozen=True)
class ShardFile:
    """One shard (or unsharded chunk) file of an array: its key and the rows it holds."""

    array: str
    key: str  # relative to the array's directory, e.g. "c/1/0/0"
    start: int  # rows [start, stop) along axis 0
    stop: int


def shard_files(name: str, array: zarr.Array, start: int = 0, stop: int | None = None) -> list[ShardFile]:
    """The shard files that ``array``'s shape implies holding rows ``[start, stop)`` (default
    all), in row order (none for 0 rows)."""
    step = array.shards or array.chunks
    counts = [-(-size // s) for size, s in zip(array.shape, step, strict=True)]
    stop = array.shape[0] if stop is None else stop
    first, last = start // step[0], -(-stop // step[0])
    files = []
    for row in range(first, min(last, counts[0])):
        for rest in np.ndindex(*counts[1:]):
            lo = row * step[0]
            key = array.metadata.encode_chunk_key((row, *rest))
            files.append(ShardFile(name, key, lo, min(lo + step[0], array.shape[0])))
    return files


def missing_shards(zarr_path: Path, arrays: dict[str, zarr.Array]) -> list[ShardFile]:
    """Shard files of ``arrays`` (stored under ``zarr_path/<name>/``) that do not exist.

    Zarr reads a missing shard as the fill value, silently: a deleted file would read as
    all-unknown grids and all-False masks. The writer stores every shard, so a missing one is
    damage, never an empty shard.
    """
    return [f for name, array in arrays.items() for f in shard_files(name, array)
            if not (Path(zarr_path) / name / f.key).is_file()]


def attrs_digest(attrs: dict[str, Any]) -> str:
    """sha256 of the group attributes as canonical JSON."""
    return hashlib.sha256(json.dumps(attrs, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _store_files(session_dir: Path) -> list[Path]:
    zarr_files = sorted(p for p in (session_dir / ZARR_NAME).rglob("*") if p.is_file())
    return [*zarr_files, session_dir / INDEX_NAME]


def make_manifest(session_dir: Path, attrs: dict[str, Any]) -> dict[str, Any]:
    """What a complete session holds: every file of the store and the index with its size,
    mtime and sha256, and the digest of the group attributes (kept in ``_SUCCESS``)."""
    session_dir = Path(session_dir)
    files = {}
    for path in _store_files(session_dir):
        stat = path.stat()
        files[path.relative_to(session_dir).as_posix()] = {
            "size": stat.st_size, "mtime_ns": stat.st_mtime_ns, "sha256": sha256_of(path)}
    return {"version": 1, "files": files, "attrs_digest": attrs_digest(attrs)}


def manifest_problems(session_dir: Path, manifest: Any, *, content: str = "changed") -> list[str]:
    """How ``session_dir`` differs from ``manifest`` (empty: it is what the build wrote).

    Files missing or of another size always count. ``content`` says when file bytes are
    hashed: ``"changed"`` only for files whose mtime differs from the manifest's (cheap: an
    untouched store is checked with stats alone, a copy that kept mtimes too), ``"all"``
    for every file (``validate``), ``"none"`` never (the reader, on open).
    """
    session_dir = Path(session_dir)
    if not isinstance(manifest, dict) or not isinstance(manifest.get("files"), dict):
        return [f"{session_dir / SUCCESS_NAME} holds no manifest of the store"]
    problems = []
    for rel, expected in manifest["files"].items():
        path = session_dir / rel
        try:
            stat = path.stat()
        except OSError:
            problems.append(f"{rel} missing")
            continue
        if stat.st_size != expected.get("size"):
            problems.append(f"{rel} is {stat.st_size} bytes, the build wrote {expected.get('size')}")
        elif _hash_it(content, stat.st_mtime_ns, expected) and sha256_of(path) != expected.get("sha256"):
            problems.append(f"{rel} changed since the build (sha256 differs)")
    if not problems and content != "none":
        problems += _attrs_problem(session_dir, manifest)
    return problems


def _hash_it(content: str, mtime_ns: int, expected: dict[str, Any]) -> bool:
    return content == "all" or (content == "changed" and mtime_ns != expected.get("mtime_ns"))


def _attrs_problem(session_dir: Path, manifest: dict[str, Any]) -> list[str]:
    try:
        attrs = dict(zarr.open_group(session_dir / ZARR_NAME, mode="r", zarr_format=3).attrs)
    except Exception as exc:  # zarr raises several unrelated types for a bad store
        return [f"{ZARR_NAME} cannot be opened ({exc})"]
    if attrs_digest(attrs) != manifest.get("attrs_digest"):
        return [f"{ZARR_NAME} attributes differ from those the build wrote"]
    return []


