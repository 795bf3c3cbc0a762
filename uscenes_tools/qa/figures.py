"""Matplotlib figures of the QA report, each returned as PNG bytes.

Uses the non-interactive Agg canvas directly (no pyplot state), so figures can be made from
worker threads and never open a window. BEV images follow the report's convention: x
(forward) points up, y (left) points left, as seen from above the vehicle.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..config import GridConfig

DPI = 100
STATE_COLOURS = {"occupied": "#c62828", "free": "#90caf9", "unknown": "#e0e0e0"}
REASON_COLOURS = ("#c62828", "#ef6c00", "#f9a825", "#6a1b9a", "#00838f", "#455a64", "#8d6e63")


def new_figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def to_png(fig: Figure) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI)
    return buffer.getvalue()


def to_jpeg(fig: Figure, quality: int = 88) -> bytes:
    """For figures that are mostly photograph: ~5x smaller than PNG and faster to encode."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="jpeg", dpi=DPI, pil_kwargs={"quality": quality})
    return buffer.getvalue()


def bev_extent(grid: GridConfig) -> tuple[float, float, float, float]:
    """``imshow`` extent for an (X, Y) array shown with x up and y to the left."""
    return (grid.y_max, grid.y_min, grid.x_min, grid.x_max)


def show_bev(ax: Axes, image: np.ndarray, grid: GridConfig, **kwargs: object) -> object:
    """Draw an (X, Y) or (X, Y, 3) array on ``ax``: row i = x, column j = y, x up, y left.

    With ``origin="lower"`` row 0 (x_min) is at the bottom; the extent runs from y_max on the
    left to y_min on the right, so the column order must be reversed to match.
    """
    artist = ax.imshow(image[:, ::-1], origin="lower", extent=bev_extent(grid), interpolation="nearest",
                       aspect="equal", **kwargs)
    ax.set_xlabel("y (m, left +)")
    ax.set_ylabel("x (m, forward)")
    return artist


def heatmaps(maps: Mapping[str, np.ndarray], grid: GridConfig, sector: np.ndarray | None,
             title: str) -> bytes:
    """One panel per (X, Y) frequency map in [0, 1]; cells outside ``sector`` are greyed."""
    fig = new_figure(4.2 * len(maps), 3.6)
    axes = fig.subplots(1, len(maps), squeeze=False)[0]
    for ax, (name, values) in zip(axes, maps.items(), strict=True):
        shown = np.ma.masked_where(~sector, values) if sector is not None else values
        artist = show_bev(ax, shown, grid, cmap="magma", vmin=0.0, vmax=1.0)
        ax.set_facecolor("#d9d9d9")
        ax.set_title(name, fontsize=10)
        fig.colorbar(artist, ax=ax, shrink=0.6, label="fraction of frames")
    fig.suptitle(title, fontsize=11)
    return to_png(fig)


def histograms(panels: Sequence[tuple[str, np.ndarray, str, Sequence[tuple[float, str]]]],
               title: str = "") -> bytes:
    """Side-by-side histograms: (title, values, x label, [(vertical line x, label), ...])."""
    fig = new_figure(4.3 * len(panels), 3.2)
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (name, values, xlabel, lines) in zip(axes, panels, strict=True):
        values = np.asarray(values, dtype=np.float64)
        values = values[np.isfinite(values)]
        if values.size:
            # A constant sample gets one visible bar instead of 40 bins of width zero.
            half = max(0.5, 0.02 * abs(float(values[0])))
            bins = 40 if np.ptp(values) > 0 else np.array([values[0] - half, values[0] + half])
            ax.hist(values, bins=bins, color="#1565c0", alpha=0.85)
            ax.ticklabel_format(axis="x", useOffset=False, style="plain")
        else:
            ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
        for x, label in lines:
            ax.axvline(x, color="#c62828", linestyle="--", linewidth=1.2, label=label)
        if lines:
            ax.legend(fontsize=8, loc="upper right")
        ax.set_title(name, fontsize=10)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("frames")
    if title:
        fig.suptitle(title, fontsize=11)
    return to_png(fig)


def stacked_bars(categories: Sequence[str], series: Mapping[str, Sequence[float]], ylabel: str,
                 title: str, colours: Mapping[str, str] | None = None) -> bytes:
    """Bars per category (scene), stacked by series (reason or cell state)."""
    fig = new_figure(max(5.0, 0.45 * len(categories) + 2.5), 3.4)
    ax = fig.subplots()
    x = np.arange(len(categories))
    bottom = np.zeros(len(categories))
    for k, (name, values) in enumerate(series.items()):
        colour = (colours or {}).get(name, REASON_COLOURS[k % len(REASON_COLOURS)])
        ax.bar(x, values, bottom=bottom, label=name, color=colour, width=0.7)
        bottom += np.asarray(values, dtype=np.float64)
    ax.set_xticks(x, categories, rotation=45 if len(categories) > 6 else 0, ha="right" if len(categories) > 6 else "center", fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    if series:
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return to_png(fig)


def clock_series(panels: Sequence[tuple[str, Sequence[tuple[str, np.ndarray, np.ndarray]], Sequence[float]]],
                 threshold_ms: float) -> bytes:
    """Per topic: (log time - header stamp) in ms against time since the scene start.

    ``panels``: (topic, [(scene, t_s (N,), latency_ms (N,)), ...], [jump t_s, ...]). The
    dashed lines at +-threshold are the pipeline's clock-offset threshold.
    """
    fig = new_figure(11.0, 2.1 * len(panels) + 0.6)
    axes = fig.subplots(len(panels), 1, squeeze=False)[:, 0]
    for ax, (topic, lines, jumps) in zip(axes, panels, strict=True):
        for scene, t_s, latency_ms in lines:
            ax.plot(t_s, latency_ms, ".", markersize=2.5, label=scene)
        for t in jumps:
            ax.axvline(t, color="#c62828", linewidth=1.0, alpha=0.7)
        for y in (threshold_ms, -threshold_ms):
            ax.axhline(y, color="#777777", linestyle="--", linewidth=0.8)
        ax.set_title(topic, fontsize=10, loc="left")
        ax.set_ylabel("log − header (ms)")
        if len(lines) <= 8:
            ax.legend(fontsize=7, loc="upper right", markerscale=3)
    axes[-1].set_xlabel("time since the scene's first message (s)")
    return to_png(fig)
