"""The dataset manifest ``DIR/manifest.json`` and the per-scene completion records.

Layout of a synthesised dataset::

    DIR/manifest.json                      written last: its presence means "complete"
    DIR/session_NN/scene_KKK.mcap          (or scene_KKK.bag, or the db3 bag dir scene_KKK/)
    DIR/session_NN/scene_KKK.truth.npz     ground truth (see ``truth``)
    DIR/session_NN/scene_KKK.scene.json    completion record: this scene's manifest entry

A scene is complete when its completion record exists, names the same scene digest
(parameters + model version) and its log and truth are there; ``synth`` skips complete
scenes. All paths in the manifest are relative to DIR, and nothing in it depends on the
wall clock or the output directory, so the same parameters give the same bytes.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Self

from ..errors import FormatError
from ..files import write_json_atomic
from ..sessions import session_dirname

MANIFEST_FORMAT = "uscenes-sim-manifest"
MANIFEST_VERSION = 1
MANIFEST_NAME = "manifest.json"
LOG_SUFFIX = {"mcap": ".mcap", "bag": ".bag", "db3": ""}


@dataclass(frozen=True)
class SceneEntry:
    session: int
    name: str
    file: str  # log, relative to DIR
    format: str
    truth: str  # truth file, relative to DIR
    digest: str  # SynthParams.scene_digest of the parameters that made it
    start_ns: int
    end_ns: int
    duration_s: float
    trajectory_kind: str
    focus: str
    frames: int  # RGB frames generated (dropped ones included)
    messages: dict[str, int]  # per topic, as recorded
    faults: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Self:
        try:
            return cls(**data)
        except TypeError as exc:
            raise FormatError(f"scene entry: {exc}") from exc


@dataclass(frozen=True)
class Manifest:
    params: dict[str, Any]  # SynthParams.to_dict()
    command: str  # the equivalent command line (without --out)
    code_version: str
    model_version: int
    pipeline: dict[str, Any]  # name, digest, topics, frames the logs were written for
    sessions: dict[str, dict[str, Any]]  # "4": {"conditions": {...}, "scenes": [SceneEntry]}

    @property
    def scenes(self) -> list[SceneEntry]:
        return [SceneEntry.from_dict(e) for s in self.sessions.values() for e in s["scenes"]]

    def to_dict(self) -> dict[str, Any]:
        totals = {"sessions": len(self.sessions), "scenes": len(self.scenes),
                  "frames": sum(e.frames for e in self.scenes)}
        return {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "totals": totals,
                **asdict(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "manifest") -> Self:
        if data.get("format") != MANIFEST_FORMAT or data.get("version") != MANIFEST_VERSION:
            raise FormatError(
                f"{where}: format {data.get('format')!r} version {data.get('version')!r}; this "
                f"code reads {MANIFEST_FORMAT!r} version {MANIFEST_VERSION}: re-run "
                "`uscenes-tools synth` with this version")
        fields = ("params", "command", "code_version", "model_version", "pipeline", "sessions")
        missing = [f for f in fields if f not in data]
        if missing:
            raise FormatError(f"{where}: missing key(s) {', '.join(missing)}")
        return cls(**{f: data[f] for f in fields})


def scene_paths(out: Path, session: int, scene: str, fmt: str) -> dict[str, Path]:
    """log, truth and record paths of one scene (absolute, under ``out``)."""
    folder = Path(out) / session_dirname(session)
    return {"log": folder / f"{scene}{LOG_SUFFIX[fmt]}",
            "truth": folder / f"{scene}.truth.npz",
            "record": folder / f"{scene}.scene.json"}


def read_scene_record(path: Path) -> SceneEntry | None:
    """The completion record at ``path``, or None when absent or unreadable (= not complete)."""
    try:
        return SceneEntry.from_dict(json.loads(Path(path).read_text()))
    except (OSError, ValueError, FormatError):
        return None


def write_manifest(out: Path, manifest: Manifest) -> Path:
    path = Path(out) / MANIFEST_NAME
    write_json_atomic(path, manifest.to_dict())
    return path


def read_manifest(out: Path) -> Manifest:
    """The manifest of a synthesised dataset; ``FormatError`` if missing or of another format."""
    path = Path(out) / MANIFEST_NAME
    if not path.is_file():
        raise FormatError(f"{path} does not exist: {out} is not a complete synthesised dataset "
                          "(an interrupted `uscenes-tools synth` leaves none; run it again)")
    try:
        data = json.loads(path.read_text())
    except ValueError as exc:
        raise FormatError(f"{path}: not valid JSON ({exc})") from exc
    return Manifest.from_dict(data, str(path))


def fault_summary(manifest: Manifest, sessions: Iterable[int] | None = None) -> str:
    """One line: the messages the simulator dropped and recorded twice, per stream, summed over
    the scenes of ``sessions`` (all by default), and any sonar clock offset it injected."""
    wanted = None if sessions is None else set(sessions)
    dropped: Counter[str] = Counter()
    duplicated: Counter[str] = Counter()
    offsets = 0
    for entry in manifest.scenes:
        if wanted is not None and entry.session not in wanted:
            continue
        for stream, counts in entry.faults.get("streams", {}).items():
            dropped[stream] += counts.get("dropped", 0)
            duplicated[stream] += counts.get("duplicated", 0)
        offsets += bool(entry.faults.get("sonar_clock_offset_ns"))
    streams = ", ".join(f"{s} {dropped[s]} / {duplicated[s]}" for s in sorted(dropped | duplicated))
    offset = f"; sonar clock offset in {offsets} scene(s)" if offsets else ""
    return f"injected faults (dropped / recorded twice): {streams or 'none'}{offset}"
