"""The BEV grid drawn into the RGB image through the stored camera geometry."""

from __future__ import annotations

import numpy as np
from helpers.frame_cameras import level_camera

from uscenes_tools.config import GridConfig
from uscenes_tools.qa.gallery import grid_lines, project_with_camera
from uscenes_tools.store import FrameCamera


def _camera(width: int = 640, height: int = 360) -> FrameCamera:
    geometry = {k: v[0] for k, v in level_camera(1, width, height).items()}
    return FrameCamera(K=geometry["camera_K"], D=geometry["camera_D"], distortion_model="",
                       width=width, height=height, T_ref_camera=geometry["T_ref_camera"])


def test_a_level_camera_sees_the_grid_as_a_perspective_floor() -> None:
    camera = _camera()
    lines = grid_lines(GridConfig(), camera, z_m=-1.0)
    assert len(lines) >= 15
    centre_line = [line for line in lines if np.allclose(line[:, 0], camera.K[0, 2], atol=1e-6)]
    assert len(centre_line) == 1  # y = 0 runs straight up the image through the principal point
    # x = const lines are horizontal, below the horizon (v > cy), and nearer lines lower
    rows = sorted((float(line[0, 1]), float(np.ptp(line[:, 1]))) for line in lines if np.ptp(line[:, 1]) < 1e-6)
    assert len(rows) >= 8 and all(v > camera.K[1, 2] for v, _ in rows)


def test_points_behind_the_camera_are_not_projected() -> None:
    pixels, in_front = project_with_camera(np.array([[-2.0, 0.0, 0.0], [3.0, 0.5, -0.2]]), _camera())
    assert list(in_front) == [False, True]
    assert np.isnan(pixels[0]).all() and np.isfinite(pixels[1]).all()
