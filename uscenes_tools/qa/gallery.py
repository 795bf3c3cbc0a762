"""The gallery picture of one frame: RGB with the sonar points projected into it, and the target.

Left: the camera image with the frame's accumulated sonar points (reference frame) projected
through the camera model (``cv2.projectPoints``, plumb_bob distortion) and coloured by range.
If the extrinsics or the intrinsics are wrong, the points do not sit on the structures they
hit: this is the calibration check. Right: the BEV target (occupied / free / unknown) with a
1 m grid, the polar-sector outline, the camera-visible wedge and the near / mid / far bands.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from matplotlib.axes import Axes
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from ..config import GridConfig
from ..geometry import invert_transform, transform_points
from ..records import CameraInfo
from ..store import FrameCamera
from ..targets_format import FREE, OCCUPIED, UNKNOWN
from . import figures

MIN_DEPTH_M = 0.05  # points closer to (or behind) the camera plane are not projected
GRID_LINE_STEP_M = 1.0  # the BEV grid lines drawn over the RGB image
TARGET_CMAP = ListedColormap([figures.STATE_COLOURS["unknown"], figures.STATE_COLOURS["free"],
                              figures.STATE_COLOURS["occupied"]])


@dataclass(frozen=True)
class Projection:
    """Sonar points projected into an image."""

    pixels: np.ndarray  # (M, 2) float64 (u, v) of the points inside the image
    depth_m: np.ndarray  # (M,) float64 depth along the camera's optical axis
    range_m: np.ndarray  # (M,) float64 distance from the reference origin (the sonar)
    num_points: int  # points given
    num_in_front: int  # of them in front of the camera

    @property
    def num_in_image(self) -> int:
        return int(self.pixels.shape[0])


def scaled_intrinsics(info: CameraInfo, width: int, height: int) -> np.ndarray:
    """K (3, 3) of ``info`` for an image of ``width x height`` (the stored image may be resized)."""
    K = np.asarray(info.K, dtype=np.float64).reshape(3, 3).copy()
    if info.width and info.height and (info.width, info.height) != (width, height):
        K[0] *= width / info.width
        K[1] *= height / info.height
    return K


def project_points(points_ref: np.ndarray, T_camera_ref: np.ndarray, info: CameraInfo,
                   width: int, height: int) -> Projection:
    """Project (N, 3) float32 ``points_ref`` into a ``width x height`` image of camera ``info``."""
    points_ref = np.asarray(points_ref, dtype=np.float64).reshape(-1, 3)
    points_camera = transform_points(T_camera_ref, points_ref)
    in_front = points_camera[:, 2] > MIN_DEPTH_M
    camera = points_camera[in_front]
    K = scaled_intrinsics(info, width, height)
    D = np.asarray(info.D, dtype=np.float64).reshape(-1)
    if camera.shape[0]:
        pixels, _ = cv2.projectPoints(camera, np.zeros(3), np.zeros(3), K, D)
        pixels = pixels.reshape(-1, 2)
    else:
        pixels = np.zeros((0, 2))
    inside = ((pixels[:, 0] >= 0) & (pixels[:, 0] < width) &
              (pixels[:, 1] >= 0) & (pixels[:, 1] < height))
    ranges = np.linalg.norm(points_ref[in_front], axis=1)
    return Projection(pixels[inside], camera[inside, 2], ranges[inside],
                      int(points_ref.shape[0]), int(in_front.sum()))


def project_with_camera(points_ref: np.ndarray, camera: FrameCamera) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) points of the reference frame -> (N, 2) pixels of the stored image, through the
    frame's stored geometry (K, distortion, T_ref_camera), and (N,) bool: in front of the camera."""
    points_camera = transform_points(invert_transform(camera.T_ref_camera), np.asarray(points_ref, np.float64))
    in_front = points_camera[:, 2] > MIN_DEPTH_M
    pixels = np.full((points_camera.shape[0], 2), np.nan)
    if not in_front.any():
        return pixels, in_front
    front = points_camera[in_front].reshape(-1, 1, 3)
    if camera.distortion_model == "equidistant":
        projected, _ = cv2.fisheye.projectPoints(front, np.zeros(3), np.zeros(3), camera.K, camera.D[:4])
    else:  # plumb_bob (5), rational_polynomial (8) or none: zero-padded coefficients are neutral
        projected, _ = cv2.projectPoints(front, np.zeros(3), np.zeros(3), camera.K, camera.D)
    pixels[in_front] = projected.reshape(-1, 2)
    return pixels, in_front


def grid_lines(grid: GridConfig, camera: FrameCamera, z_m: float, step_m: float = GRID_LINE_STEP_M,
               samples: int = 60) -> list[np.ndarray]:
    """The BEV grid's lines every ``step_m`` metres (x and y), at height ``z_m`` of the reference
    frame, as (M, 2) pixel polylines in the stored image (parts behind the camera removed).
    A wrong calibration shows at a glance: the lines then miss the seabed's features."""
    xs = np.arange(np.ceil(grid.x_min / step_m), np.floor(grid.x_max / step_m) + 1) * step_m
    ys = np.arange(np.ceil(grid.y_min / step_m), np.floor(grid.y_max / step_m) + 1) * step_m
    lines = [np.column_stack([np.full(samples, x), np.linspace(grid.y_min, grid.y_max, samples)]) for x in xs]
    lines += [np.column_stack([np.linspace(grid.x_min, grid.x_max, samples), np.full(samples, y)]) for y in ys]
    out = []
    for line in lines:
        pixels, in_front = project_with_camera(np.column_stack([line, np.full(samples, z_m)]), camera)
        inside = in_front & (np.abs(pixels[:, 0] - camera.width / 2) < camera.width) & \
            (np.abs(pixels[:, 1] - camera.height / 2) < camera.height)  # keep near the image
        if inside.sum() >= 2:
            out.append(pixels[inside])
    return out


def band_edges(bands_m: Sequence[float]) -> list[tuple[str, float, float]]:
    """``[0.5, 3, 6, 10]`` -> [("near", 0.5, 3), ("mid", 3, 6), ("far", 6, 10)]."""
    names = ("near", "mid", "far") if len(bands_m) == 4 else tuple(f"band {k}" for k in range(len(bands_m) - 1))
    return [(names[k], float(bands_m[k]), float(bands_m[k + 1])) for k in range(len(bands_m) - 1)]


def render_frame(image_rgb: np.ndarray, projection: Projection | None, target: np.ndarray | None,
                 visible: np.ndarray, sector: np.ndarray, grid: GridConfig,
                 bands_m: Sequence[float], title: str, max_range_m: float, fmt: str = "png",
                 lines: Sequence[np.ndarray] = ()) -> bytes:
    """The gallery picture of one frame, PNG or (``fmt="jpeg"``) JPEG bytes.

    ``image_rgb`` (H, W, 3) uint8; ``target`` (X, Y) uint8 three-state, None for a dropped
    frame (drawn all unknown); ``visible`` and ``sector`` (X, Y) bool; ``projection`` None
    when the points could not be recomputed; ``lines`` pixel polylines drawn over the image
    (``grid_lines``: the BEV grid through the stored camera geometry).
    """
    height, width = image_rgb.shape[:2]
    image_width_in = 5.2 * width / max(height, 1) * 0.75
    fig = figures.new_figure(image_width_in + 5.6, 5.0)
    left, right = fig.subplots(1, 2, width_ratios=[image_width_in, 5.0])
    _draw_camera(left, image_rgb, projection, max_range_m, fig)
    for line in lines:
        left.plot(line[:, 0], line[:, 1], color="white", linewidth=0.6, alpha=0.55)
    left.set_xlim(0, width)
    left.set_ylim(height, 0)
    _draw_target(right, np.zeros(sector.shape, np.uint8) if target is None else target, visible,
                 sector, grid, bands_m)
    if target is None:
        right.set_title("no target (frame dropped)", fontsize=10)
    fig.suptitle(title, fontsize=11)
    return figures.to_jpeg(fig) if fmt == "jpeg" else figures.to_png(fig)


def _draw_camera(ax: Axes, image_rgb: np.ndarray, projection: Projection | None,
                 max_range_m: float, fig: Figure) -> None:
    ax.imshow(image_rgb, interpolation="bilinear")
    ax.set_axis_off()
    if projection is None:
        ax.set_title("RGB (accumulated points unavailable)", fontsize=10)
        return
    order = np.argsort(-projection.depth_m)  # far first, so near points are drawn on top
    dots = ax.scatter(projection.pixels[order, 0], projection.pixels[order, 1],
                      c=projection.range_m[order], cmap="turbo", vmin=0.0, vmax=max_range_m,
                      s=1.2, linewidths=0, alpha=0.6)
    fig.colorbar(dots, ax=ax, shrink=0.7, label="range from sonar (m)")
    ax.set_title(
        f"RGB + accumulated sonar points: {projection.num_in_image} of "
        f"{projection.num_points} in the image", fontsize=10)


def _draw_target(ax: Axes, target: np.ndarray, visible: np.ndarray, sector: np.ndarray,
                 grid: GridConfig, bands_m: Sequence[float]) -> None:
    figures.show_bev(ax, target, grid, cmap=TARGET_CMAP, vmin=UNKNOWN - 0.5, vmax=OCCUPIED + 0.5)
    extent = figures.bev_extent(grid)
    ys = grid.y_min + (np.arange(target.shape[1]) + 0.5) * grid.resolution
    xs = grid.x_min + (np.arange(target.shape[0]) + 0.5) * grid.resolution
    ax.contour(ys, xs, sector.astype(float), levels=[0.5], colors="#424242", linewidths=1.0)
    ax.contour(ys, xs, visible.astype(float), levels=[0.5], colors="#2e7d32", linewidths=1.6)
    for name, lo, hi in band_edges(bands_m):
        ax.axhline(lo, color="#6a1b9a", linestyle=":", linewidth=1.0)
        ax.text(extent[1] + 0.2, (lo + hi) / 2, name, color="#6a1b9a", fontsize=8,
                ha="right", va="center")
    ax.axhline(bands_m[-1], color="#6a1b9a", linestyle=":", linewidth=1.0)
    ax.set_xticks(np.arange(np.ceil(grid.y_min), grid.y_max + 1e-9, 1.0), minor=True)
    ax.set_yticks(np.arange(np.ceil(grid.x_min), grid.x_max + 1e-9, 1.0), minor=True)
    ax.grid(which="both", color="white", linewidth=0.4, alpha=0.8)
    counts = {name: int(np.count_nonzero((target == code) & sector))
              for name, code in (("occupied", OCCUPIED), ("free", FREE), ("unknown", UNKNOWN))}
    handles = [Patch(color=figures.STATE_COLOURS[n], label=f"{n} ({c})") for n, c in counts.items()]
    handles += [Patch(facecolor="none", edgecolor="#2e7d32", label="camera-visible"),
                Patch(facecolor="none", edgecolor="#424242", label="polar sector")]
    ax.legend(handles=handles, fontsize=7, loc="lower left", framealpha=0.85)
    ax.set_title("BEV target (cells in sector)", fontsize=10)
