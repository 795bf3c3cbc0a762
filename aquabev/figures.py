"""Pictures of BEV grids: the qualitative figure of ``aquabev eval`` and ``predict``'s PNGs.

BEV arrays are ``(X, Y)`` with i forward and j to the LEFT; for display they are shown with
forward up and left on the left, i.e. ``grid[::-1, ::-1]`` as an image (row 0 = farthest).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from uscenes_tools.config import GridConfig

# three-state colours: unknown grey, free blue-white, occupied dark orange; outside sector black
STATE_COLOURS = np.array([[0.55, 0.55, 0.55], [0.85, 0.92, 1.0], [0.85, 0.33, 0.05]])
OUTSIDE = np.array([0.0, 0.0, 0.0])


def display(bev: np.ndarray) -> np.ndarray:
    """``(X, Y, ...)`` BEV array -> image orientation (forward up, left on the left)."""
    return bev[::-1, ::-1]


def extent(grid: GridConfig) -> list[float]:
    """imshow extent [left, right, bottom, top] in metres for ``display``-ed arrays (y to the left)."""
    return [grid.y_max, grid.y_min, grid.x_min, grid.x_max]


def probability_rgb(prob: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``(X, Y)`` probabilities -> ``(X, Y, 3)`` float RGB (magma), black outside ``valid``."""
    rgb = plt.get_cmap("magma")(np.clip(prob, 0, 1))[..., :3]
    rgb[~valid] = OUTSIDE
    return rgb


def state_rgb(grid: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``(X, Y)`` three-state uint8 -> ``(X, Y, 3)`` float RGB, black outside ``valid``."""
    rgb = STATE_COLOURS[np.clip(grid, 0, 2)]
    rgb[~valid] = OUTSIDE
    return rgb


def save_probability_png(path: Path, prob: np.ndarray, valid: np.ndarray) -> None:
    """One BEV probability map as a PNG, one pixel per cell, forward up, left on the left."""
    plt.imsave(path, display(probability_rgb(prob, valid)))


def qualitative_figure(examples: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                       grid: GridConfig, path: Path) -> None:
    """One row per example: RGB | predicted probability | target (three states)."""
    fig, axes = plt.subplots(len(examples), 3, figsize=(10, 2.8 * len(examples)), squeeze=False)
    for row, (image, prob, target, valid) in zip(axes, examples, strict=True):
        row[0].imshow(image)
        row[1].imshow(display(probability_rgb(prob, valid)), extent=extent(grid))
        row[2].imshow(display(state_rgb(target, valid)), extent=extent(grid))
        for ax in row:
            ax.set_xticks([])
            ax.set_yticks([])
    for ax, title in zip(axes[0], ("RGB", "prediction p(occupied)", "target"), strict=True):
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
