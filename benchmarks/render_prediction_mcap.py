"""Draw one frame of a ``predict --log`` MCAP, read back with the mcap library: camera image,
prediction, target, comparison, and the Visible IoU over the log. The docs' stand-in for a
Foxglove screenshot (no Foxglove app runs here).

    .venv/bin/python benchmarks/render_prediction_mcap.py runs/scene_000.predictions.mcap \
        --frame 120 --out docs/img/predict_log_frame.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

TOPICS = ("/uscenes/camera/image", "/aquabev/prediction", "/uscenes/target/grid", "/aquabev/comparison",
          "/aquabev/visible_iou")


def read_back(path: Path) -> dict[str, list[tuple[int, object]]]:
    out: dict[str, list[tuple[int, object]]] = {t: [] for t in TOPICS}
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages(topics=list(TOPICS)):
            out[channel.topic].append((message.log_time, decoded))
    return out


def grid_image(msg) -> np.ndarray:
    """OccupancyGrid -> display array (forward up, left on the left), -1 as NaN."""
    cells = np.asarray(msg.data, dtype=np.int8).reshape(msg.info.height, msg.info.width).T.astype(float)
    cells[cells < 0] = np.nan
    return cells[::-1, ::-1]


def camera_image(msg) -> np.ndarray:
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if hasattr(msg, "format"):  # CompressedImage
        return cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return data.reshape(msg.height, msg.width, -1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mcap", type=Path)
    parser.add_argument("--frame", type=int, default=0, help="index among the prediction messages")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    topics = read_back(args.mcap)
    t, prediction = topics["/aquabev/prediction"][args.frame]
    at = {name: dict(msgs).get(t) for name, msgs in topics.items()}
    fig = plt.figure(figsize=(13, 4.8), constrained_layout=True)
    grid = fig.add_gridspec(2, 4, height_ratios=[2.2, 1])
    panels = [("camera", camera_image(at["/uscenes/camera/image"]), None),
              ("prediction (p, %)", grid_image(prediction), "magma"),
              ("target: black free, white occupied, grey unknown", grid_image(at["/uscenes/target/grid"]), "gray"),
              ("green hit, red miss, yellow false alarm", camera_image(at["/aquabev/comparison"]), None)]
    for k, (title, image, cmap) in enumerate(panels):
        ax = fig.add_subplot(grid[0, k])
        colours = None
        if cmap:
            colours = plt.get_cmap(cmap).copy()
            colours.set_bad("0.55" if cmap == "gray" else "white")  # unknown / outside the sector
        ax.imshow(image, cmap=colours, vmin=0 if cmap else None, vmax=100 if cmap else None)
        ax.set_title(title, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    ious = topics["/aquabev/visible_iou"]
    start = ious[0][0]
    ax = fig.add_subplot(grid[1, :])
    ax.plot([(s - start) / 1e9 for s, _ in ious], [100 * m.data for _, m in ious], lw=1)
    ax.axvline((t - start) / 1e9, color="k", lw=0.8)
    ax.set_xlabel("log time (s)")
    ax.set_ylabel("/aquabev/visible_iou (%)")
    fig.suptitle(f"{args.mcap.name}, frame {args.frame}: read back from the MCAP", fontsize=10)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=90)
    print(args.out)


if __name__ == "__main__":
    main()
