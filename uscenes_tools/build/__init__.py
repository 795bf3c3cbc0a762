"""``build-targets``: raw logs of a session -> ``targets.zarr`` + ``frames.parquet``.

Per scene (one log; scenes are independent and run in a process pool):
read -> align -> for each aligned frame: accumulate -> ray cast -> masks -> one part file.
Then, in the main process, the parts are merged in scene order into the store.

Atomicity and resume (``docs/targets_format.md``):

- ``session_NN/.parts/<scene>.npz`` + ``<scene>.json``: a finished scene, each written under a
  temporary name and renamed; the JSON, renamed last, is the part's completion marker. It is
  keyed by the input's size and mtime, the pipeline digest and the code/format version, so a
  re-run reuses finished scenes and a changed input or definition rebuilds them.
- ``targets.zarr`` and ``frames.parquet`` are written under temporary names and renamed into
  place; ``_SUCCESS`` is written last. The build removes an old ``_SUCCESS`` before touching
  anything, so a session is only ever visible as complete when it is.
- One build per session output at a time: ``session_NN/.lock`` (``flock``, released by the
  kernel if the build dies) is held for the whole build; clean-up of temporary files happens
  only under it. ``_SUCCESS`` holds a manifest of the store, which "up to date" verifies.
- Same input + definition -> identical arrays: nothing depends on scheduling, wall clock or
  unseeded randomness (subsampling seeds derive from the frame identity).

Memory does not grow with the session: a worker holds one scene, the merge one part plus one
shard of pending rows per array.

One module per job: ``inputs`` (what a session folder holds), ``scene`` (one scene's
targets), ``producers`` (what each per-frame array of ``targets_format.ARRAYS`` holds for a
written frame, and the buffers that collect them), ``parts`` (a finished scene on disk),
``workers`` (the process pool), ``cluster`` (the Dask executor: every scene of every session
one task on a Dask cluster; ``docs/cluster.md``), ``session`` (lock, resume, merge,
``_SUCCESS``; ``SessionBuild`` is one session's build in steps, which both executors drive),
``console`` (the command and its output). Everything public is importable from
``uscenes_tools.build``, except ``cluster``: it imports dask (the ``cluster`` extra), so only
``console`` imports it, and only for ``--executor dask``.
"""

from __future__ import annotations

from .console import (
    build_targets_command,
    print_summary,
)
from .inputs import (
    LOG_SUFFIXES,
    SceneInput,
    discover_scenes,
    input_fingerprint,
    session_raw_dir,
    skipped_inputs,
)
from .parts import (
    PARTS_DIR,
    PartMeta,
    part_key,
    part_paths,
    read_part_meta,
    write_part,
)
from .scene import (
    SceneTargets,
    frame_has_camera,
    scene_camera,
    targets_from_streams,
    with_row,
)
from .session import (
    BuildSummary,
    EmptySessionError,
    ProgressFn,
    SessionBuild,
    build_session,
    check_out_dir,
)
from .workers import (
    SceneJob,
    SceneOutcome,
    build_scene,
    scene_results,
)

__all__ = [
    "LOG_SUFFIXES",
    "PARTS_DIR",
    "BuildSummary",
    "EmptySessionError",
    "PartMeta",
    "ProgressFn",
    "SceneInput",
    "SceneJob",
    "SceneOutcome",
    "SceneTargets",
    "SessionBuild",
    "build_scene",
    "build_session",
    "build_targets_command",
    "check_out_dir",
    "discover_scenes",
    "frame_has_camera",
    "input_fingerprint",
    "part_key",
    "part_paths",
    "print_summary",
    "read_part_meta",
    "scene_camera",
    "scene_results",
    "session_raw_dir",
    "skipped_inputs",
    "targets_from_streams",
    "with_row",
    "write_part",
]
