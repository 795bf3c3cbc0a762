"""Camera geometry for stores that tests write directly (format version 2 stores every frame's).

A level pinhole at the BEV origin, looking along +x: its visible mask is the wedge
|azimuth| < hfov / 2 within the sector (``masks.camera_visible_mask``).
"""

from __future__ import annotations

import numpy as np

from uscenes_tools.targets_format import NUM_DISTORTION

# Optical frame (x right, y down, z forward) in the REP-103 reference frame (x fwd, y left, z up).
R_REF_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def level_camera(n: int, width: int, height: int, hfov_deg: float = 70.0) -> dict[str, np.ndarray]:
    """``camera_K``, ``camera_D``, ``T_ref_camera`` of ``n`` frames, for a ``TargetsBlock``."""
    fx = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    # Centred with integer pixel centres: the image spans [-0.5, width - 0.5].
    K = np.array([[fx, 0.0, (width - 1) / 2], [0.0, fx, (height - 1) / 2], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = R_REF_OPTICAL
    return {"camera_K": np.tile(K, (n, 1, 1)), "camera_D": np.zeros((n, NUM_DISTORTION)),
            "T_ref_camera": np.tile(T, (n, 1, 1))}
