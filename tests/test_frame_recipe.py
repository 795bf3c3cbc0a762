"""One frame recipe for the build and QA: the points the gallery draws, ray-cast again, give
the grid the build stored."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from helpers.wall_scene import CFG, write_session

from uscenes_tools.build import build_session
from uscenes_tools.frame_recipe import frame_cloud, frame_targets
from uscenes_tools.qa.inputs import scene_logs
from uscenes_tools.qa.render import frame_row, replay_scene
from uscenes_tools.raycast import raycast_bev_indexed
from uscenes_tools.store import TargetsReader


def test_the_gallery_points_ray_cast_to_the_stored_grid(tmp_path: Path) -> None:
    write_session(tmp_path / "raw", scenes=1)
    reader = TargetsReader(build_session(4, tmp_path / "raw", tmp_path / "out", CFG).out_dir)
    (scene_log,) = scene_logs(reader.attrs, None)
    replay = replay_scene(scene_log, CFG, reader.session)
    compared = 0
    for frame_index in range(0, 40, 5):
        row = frame_row(reader, scene_log.scene, frame_index)
        if row.row < 0:
            continue
        aligned = replay.frame(frame_index, row.stamp_ns)
        drawn = replay.points_ref(aligned, CFG)  # what the gallery and the export show
        cloud = frame_cloud(replay.alignment, aligned, CFG, reader.session, scene_log.scene)
        assert np.array_equal(drawn, cloud.points)
        grid = raycast_bev_indexed(cloud.points[:, :2], cloud.origins[:, :2], cloud.scan_index,
                                   CFG.grid).three_state()
        stored = reader.targets(row.row)[0]
        assert np.array_equal(grid, stored)
        made = frame_targets(replay.alignment, aligned, CFG, reader.session, scene_log.scene)
        assert np.array_equal(made.grid, stored)
        compared += 1
    assert compared >= 6
