"""Integrity of a store: the manifest of ``_SUCCESS`` (every file the build wrote, with its
size and sha256) and how a store differs from it. The shard files that the arrays' shapes
imply are ``arrays``' (``missing_shards``)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from ..errors import FormatError
from ..files import sha256_of
from .arrays import open_group
from .layout import INDEX_NAME, SUCCESS_NAME, ZARR_NAME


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
        attrs = dict(open_group(session_dir / ZARR_NAME).attrs)
    except FormatError as exc:
        return [str(exc)]
    if attrs_digest(attrs) != manifest.get("attrs_digest"):
        return [f"{ZARR_NAME} attributes differ from those the build wrote"]
    return []
