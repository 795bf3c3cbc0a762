"""The picture of docs/sensor_models.md: camera frames beside their sonar clouds.

    python -m uscenes_tools.sim.figures [--out docs/img/sensor_models.png]

For a training session and the held-out session 4, one simulated camera frame, the same
frame with the nearest sonar scan projected into it (coloured by range), and that scan seen
from above in the BEV reference frame (x forward, y left) with the camera's field of view.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..config import load_pipeline
from ..geometry import flu_reference_rotation, invert_transform, transform_points
from .camera import PinholeCamera
from .params import SynthParams
from .scene import SceneSpec, SimulatedScene, simulate_scene

DEFAULT_OUT = Path(__file__).resolve().parents[2] / "docs" / "img" / "sensor_models.png"
PANELS = ((SceneSpec(2, 1), "session 2 (training)"), (SceneSpec(4, 0), "session 4 (held out)"))


@dataclass(frozen=True)
class FramePair:
    image: np.ndarray  # (H, W, 3) uint8 RGB
    points_sonar: np.ndarray  # (N, 3) float32 driver frame
    T_optical_sonar: np.ndarray  # (4, 4) true, camera at its stamp <- sonar at its stamp
    T_ref_sonar: np.ndarray  # (4, 4) BEV reference frame at the camera stamp <- sonar
    camera: PinholeCamera
    dt_ms: float  # sonar stamp - camera stamp


def frame_pair(sim: SimulatedScene, params: SynthParams, at: float = 0.5) -> FramePair:
    """The camera frame at fraction ``at`` of the scene and the sonar scan nearest to it."""
    messages = sim.recording.messages
    images = [m for m in messages if m.kind == "image"]
    scans = [m for m in messages if m.kind == "sonar"]
    image_msg = images[int(at * (len(images) - 1))]
    t_image = image_msg.record.stamp_ns
    offset = sim.truth.meta["faults"]["sonar_clock_offset_ns"]
    scan_msg = min(scans, key=lambda m: abs(m.record.stamp_ns - offset - t_image))
    t_scan = scan_msg.record.stamp_ns - offset
    truth = sim.truth
    T_world_optical = truth.T_world_base_at(np.array([t_image]))[0] @ truth.T_base_optical
    T_world_sonar = truth.T_world_sonar_at(np.array([t_scan]))[0]
    T_world_ref = (truth.T_world_base_at(np.array([t_image]))[0] @ truth.T_base_sonar
                   @ flu_reference_rotation(truth.T_base_sonar))
    bgr = cv2.imdecode(np.frombuffer(image_msg.record.data, np.uint8), cv2.IMREAD_COLOR)
    camera = PinholeCamera(params.width, params.height, truth.arrays["camera/K"],
                           truth.arrays["camera/D"])
    return FramePair(bgr[..., ::-1].copy(), scan_msg.record.points,
                     invert_transform(T_world_optical) @ T_world_sonar,
                     invert_transform(T_world_ref) @ T_world_sonar, camera,
                     (t_scan - t_image) / 1e6)


def draw(pairs: list[tuple[FramePair, str]], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(pairs), 3, figsize=(15, 3.1 * len(pairs)),
                             gridspec_kw={"width_ratios": [1.6, 1.6, 1.0]})
    for row, (pair, title) in zip(np.atleast_2d(axes), pairs, strict=True):
        _camera_panel(row[0], pair, f"{title}: camera frame")
        scatter = _overlay_panel(row[1], pair, f"sonar scan ({pair.dt_ms:+.0f} ms) in the image")
        _bev_panel(row[2], pair, "sonar scan from above (BEV frame)")
    fig.colorbar(scatter, ax=np.atleast_2d(axes)[:, 1], label="range (m)", shrink=0.8)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)


def _camera_panel(ax, pair: FramePair, title: str) -> None:
    ax.imshow(pair.image)
    ax.set_title(title, fontsize=10)
    ax.axis("off")


def _overlay_panel(ax, pair: FramePair, title: str):
    """The scan's points drawn into the frame as 2 x 2 pixel dots coloured by range."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import Normalize

    points = transform_points(pair.T_optical_sonar, pair.points_sonar.astype(np.float64))
    front = points[:, 2] > 0.2
    pixels = np.floor(pair.camera.project(points[front])).astype(int)
    w, h = pair.camera.width, pair.camera.height
    inside = ((pixels[:, 0] >= 0) & (pixels[:, 0] < w - 1) & (pixels[:, 1] >= 0) &
              (pixels[:, 1] < h - 1))
    ranges = np.linalg.norm(pair.points_sonar[front][inside], axis=1)
    norm, cmap = Normalize(0.0, 10.0), plt.get_cmap("turbo")
    colours = (255 * cmap(norm(ranges))[:, :3]).astype(np.uint8)
    overlay = pair.image.copy()
    u, v = pixels[inside, 0], pixels[inside, 1]
    for du in (0, 1):
        for dv in (0, 1):
            overlay[v + dv, u + du] = colours
    ax.imshow(overlay)
    ax.set_title(title, fontsize=10)
    ax.axis("off")
    return plt.cm.ScalarMappable(norm=norm, cmap=cmap)


def _bev_panel(ax, pair: FramePair, title: str) -> None:
    ref = transform_points(pair.T_ref_sonar, pair.points_sonar.astype(np.float64))
    ax.scatter(-ref[:, 1], ref[:, 0], c=ref[:, 2], s=0.4, cmap="viridis")
    half = 0.5 * pair.camera.camera_info(0, "").horizontal_fov_rad
    for sign in (-1, 1):
        ax.plot([0, 12 * np.sin(sign * half)], [0, 12 * np.cos(half)], "w--", lw=0.8)
    ax.set_facecolor("0.15")
    ax.set_xlim(-7.5, 7.5)
    ax.set_ylim(0, 10)
    ax.set_aspect("equal")
    ax.set_xlabel("-y (m, right)")
    ax.set_ylabel("x (m, forward)")
    ax.set_title(title, fontsize=10)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--seconds", type=float, default=12.0)
    args = parser.parse_args()
    cfg = load_pipeline("uscenes")
    pairs = []
    for spec, title in PANELS:
        params = SynthParams(sessions=(spec.session,), seconds=args.seconds, faults=False)
        pairs.append((frame_pair(simulate_scene(spec, params, cfg), params), title))
    draw(pairs, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
