"""A finished scene on disk (``.parts/<scene>.npz`` + ``.json``, the resume unit) and its key."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..config import PipelineConfig, StoreConfig
from ..diagnose import Diagnosis
from ..files import atomic_output, write_json_atomic
from ..store import (
    FrameRow,
    block_specs,
)
from ..targets_format import FORMAT_VERSION
from .inputs import SceneInput, input_fingerprint
from .scene import SceneTargets

PARTS_DIR = ".parts"


# ---------------------------------------------------------------------------------------------
# Parts (resume unit)


def part_key(scene: SceneInput, cfg: PipelineConfig) -> dict[str, Any]:
    """What a finished scene part depends on; a mismatch rebuilds the scene.

    The ``store`` section (shard size, compression) only matters to the merge, so changing it
    reuses every part. The arrays a part holds are the format's: a part of other arrays is
    rebuilt, not merged short of one.
    """
    without_store = dataclasses.replace(cfg, store=StoreConfig())
    return {"input": scene.path.name, **input_fingerprint(scene.path), "index": scene.index,
            "pipeline_digest": without_store.digest(), "code_version": __version__,
            "format_version": FORMAT_VERSION, "arrays": [spec.name for spec in block_specs()]}


def part_paths(parts_dir: Path, scene: str) -> tuple[Path, Path]:
    return parts_dir / f"{scene}.npz", parts_dir / f"{scene}.json"


@dataclass(frozen=True, kw_only=True)
class PartMeta:
    """The JSON beside a finished scene part (``.parts/<scene>.json``): what the part was built
    from, and what the merge needs of it. Written last, so its presence marks the part complete."""

    key: dict[str, Any]  # part_key: a mismatch rebuilds the scene
    scene: str
    sha256: str  # of the log
    num_written: int
    rgb_bytes: int
    rows: tuple[FrameRow, ...]  # every RGB frame of the scene; row = index within the part
    clocks: tuple[dict[str, Any], ...]  # ClockReport.to_dict() per topic
    problems: tuple[str, ...]
    diagnoses: tuple[Diagnosis, ...]

    def to_dict(self) -> dict[str, Any]:
        return {"key": self.key, "scene": self.scene, "sha256": self.sha256,
                "num_written": self.num_written, "rgb_bytes": self.rgb_bytes,
                "rows": [r.to_dict() for r in self.rows], "clocks": list(self.clocks),
                "problems": list(self.problems), "diagnoses": [d.to_dict() for d in self.diagnoses]}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PartMeta:
        return cls(key=data["key"], scene=data["scene"], sha256=data["sha256"],
                   num_written=int(data["num_written"]), rgb_bytes=int(data["rgb_bytes"]),
                   rows=tuple(FrameRow.from_dict(r) for r in data["rows"]), clocks=tuple(data["clocks"]),
                   problems=tuple(data["problems"]),
                   diagnoses=tuple(Diagnosis.from_dict(d) for d in data.get("diagnoses", ())))


def read_part_meta(parts_dir: Path, scene: SceneInput, cfg: PipelineConfig) -> PartMeta | None:
    """The metadata of a reusable part of ``scene``, or None (missing, stale or unreadable)."""
    npz, meta_path = part_paths(parts_dir, scene.name)
    try:
        data = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if data.get("key") != part_key(scene, cfg) or not npz.is_file():
        return None
    try:
        return PartMeta.from_dict(data)
    except (KeyError, TypeError, ValueError):  # a part of another layout: rebuild the scene
        return None


def write_part(parts_dir: Path, scene: SceneInput, cfg: PipelineConfig, targets: SceneTargets,
               sha256: str) -> PartMeta:
    """Save a finished scene: arrays, then the JSON that marks the part complete."""
    npz, meta_path = part_paths(parts_dir, scene.name)
    with atomic_output(npz) as tmp, tmp.open("wb") as fh:
        np.savez(fh, **targets.frames.arrays)
    meta = PartMeta(key=part_key(scene, cfg), scene=scene.name, sha256=sha256,
                    num_written=targets.num_written, rgb_bytes=int(targets.frames.rgb_offsets[-1]),
                    rows=tuple(targets.rows), clocks=tuple(targets.clocks), problems=tuple(targets.problems),
                    diagnoses=tuple(targets.diagnoses))
    write_json_atomic(meta_path, meta.to_dict())
    return meta


