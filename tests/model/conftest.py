"""Fixtures of the aquabev tests: tiny, learnable sessions written with the real store writer.

Each synthetic frame holds one round obstacle at a random azimuth and range. The target is the
first-return picture of it (occupied disc, free cells in front of it along every ray of the
sector, unknown behind); the RGB image shows a bright disc whose column follows the azimuth
(left in the image = positive azimuth = left in the BEV) and whose size and height follow the
range, so a model can learn the mapping.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers.frame_cameras import level_camera

from uscenes_tools import store
from uscenes_tools.config import PipelineConfig, StoreConfig
from uscenes_tools.sessions import session_dirname

CFG = PipelineConfig()
HFOV_DEG = 80.0


def _cell_polar(cfg: PipelineConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    g = cfg.grid
    nx, ny = g.shape
    x = g.x_min + (np.arange(nx) + 0.5) * g.resolution
    y = g.y_min + (np.arange(ny) + 0.5) * g.resolution
    xx, yy = np.meshgrid(x, y, indexing="ij")
    return xx, yy, np.hypot(xx, yy), np.degrees(np.arctan2(yy, xx))


def synthetic_frame(rng: np.random.Generator, image_hw: tuple[int, int], cfg: PipelineConfig = CFG
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(image (H, W, 3) uint8 RGB, grid (X, Y) uint8, visible (X, Y) bool, sector (X, Y) bool)."""
    xx, yy, r, theta = _cell_polar(cfg)
    sector = (r >= cfg.polar.range_min) & (r < cfg.polar.range_max) & (np.abs(theta) <= cfg.polar.azimuth_max_deg)
    az = rng.uniform(-35, 35)
    dist = rng.uniform(2.0, 8.0)
    radius = 0.6
    ox, oy = dist * math.cos(math.radians(az)), dist * math.sin(math.radians(az))
    disc = np.hypot(xx - ox, yy - oy) <= radius
    shadow_half = math.degrees(math.asin(min(radius / dist, 1.0)))
    behind = (np.abs(theta - az) <= shadow_half) & (r > dist - radius)
    grid = np.where(sector, 1, 0).astype(np.uint8)
    grid[behind & sector] = 0
    grid[disc & sector] = 2
    visible = sector & (np.abs(theta) <= HFOV_DEG / 2)
    h, w = image_hw
    image = np.full((h, w, 3), (20, 60, 90), np.uint8)
    u = w / 2 - math.tan(math.radians(az)) / math.tan(math.radians(HFOV_DEG / 2)) * w / 2
    v = h * (0.35 + 0.5 * (1 - dist / 10))
    cv2.circle(image, (round(u), round(v)), max(2, round(w * 0.25 / dist)), (230, 210, 120), -1)
    return image, grid, visible, sector


def write_synthetic_session(root: Path, session: int, num_frames: int, seed: int,
                            image_hw: tuple[int, int] = (48, 80), frames_per_shard: int = 8) -> Path:
    """A complete ``root/session_NN`` (zarr + frames.parquet + _SUCCESS) of synthetic frames."""
    rng = np.random.default_rng(seed)
    frames = [synthetic_frame(rng, image_hw) for _ in range(num_frames)]
    jpegs = [cv2.imencode(".jpg", cv2.cvtColor(f[0], cv2.COLOR_RGB2BGR))[1].tobytes() for f in frames]
    path = root / session_dirname(session)
    path.mkdir(parents=True)
    scene = f"scene_{session:02d}0"
    attrs = store.make_attrs(session=session, scenes=[scene], num_frames=num_frames, cfg=CFG,
                             provenance={"inputs": [], "code_version": "test", "command": "aquabev tests"})
    writer = store.TargetsWriter(path / store.ZARR_NAME, grid=CFG.grid, sector=frames[0][3],
                                 store_cfg=StoreConfig(frames_per_shard=frames_per_shard))
    grid = np.stack([f[1] for f in frames])
    stamps = np.arange(num_frames, dtype=np.int64) * 100_000_000
    writer.append(store.TargetsBlock(start=0, arrays=dict(
        grid=grid, observed=grid > 0, visible=np.stack([f[2] for f in frames]),
        rgb_bytes=np.frombuffer(b"".join(jpegs), np.uint8),
        rgb_offsets=np.cumsum([0, *map(len, jpegs)]).astype(np.int64), stamp_ns=stamps,
        T_world_ref=np.tile(np.eye(4), (num_frames, 1, 1)), scene_index=np.zeros(num_frames, np.int32),
        frame_index=np.arange(num_frames, dtype=np.int32),
        **level_camera(num_frames, image_hw[1], image_hw[0]))))
    writer.close(attrs)
    rows = [store.FrameRow(session=session, scene=scene, scene_index=0, frame_index=i, row=i,
                           stamp_ns=int(stamps[i]), log_time_ns=int(stamps[i]), rgb_encoding="jpeg",
                           rgb_width=image_hw[1], rgb_height=image_hw[0]) for i in range(num_frames)]
    store.write_index(path / store.INDEX_NAME, rows)
    (path / store.SUCCESS_NAME).write_text(json.dumps({"num_frames": num_frames}))
    return path


@pytest.fixture(scope="session")
def shard_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Sessions 2..8 of a few synthetic frames each (train 2,3,6,7,8 / val 5 / test 4)."""
    root = tmp_path_factory.mktemp("aquabev_shards")
    for session in (2, 3, 4, 5, 6, 7, 8):
        write_synthetic_session(root, session, num_frames=12 if session not in (4, 5) else 10, seed=session)
    return root
