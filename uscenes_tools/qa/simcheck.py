"""Simulated sessions: targets against the simulator's oracle, injected faults against QA.

``uscenes-tools synth --out DIR`` writes ``DIR/manifest.json`` (what it injected, per scene)
beside ``DIR/session_NN/<scene>.mcap`` and ``<scene>.truth.npz``. When the raw logs of a
session sit in such a tree, QA compares:

- each written target with ``oracle_bev`` (the occupancy a perfect sensor would give at the
  frame's true pose), over the polar sector: IoU of occupied cells, occupied precision, and
  the fraction of target-free cells that are truly occupied;
- each injected fault with what the report found independently from the logs: dropped
  messages (gaps' missing counts), duplicated messages, and the sonar clock offset.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..errors import FormatError
from .inputs import SceneLog

log = logging.getLogger(__name__)

MANIFEST_NAME = "manifest.json"


def find_manifest(logs: Sequence[SceneLog]) -> Path | None:
    """``manifest.json`` of the synth tree holding these logs (two levels up), or None."""
    if not logs:
        return None
    candidate = logs[0].path.resolve().parent.parent / MANIFEST_NAME
    return candidate if candidate.is_file() else None


def read_manifest(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise FormatError(f"{path}: not a readable simulator manifest ({exc})") from exc
