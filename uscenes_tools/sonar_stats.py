"""Realism statistics of a 3-D imaging sonar, from any sonar source the toolkit reads.

A scan is a list of points in the driver frame (x forward, y right, z down); each point's
beam (row i, column j) is recovered from its angles on the device's beam grid (the Range
Image Protocol's yaw = j/(W-1) fov_h - fov_h/2, pitch = i/(H-1) fov_v - fov_v/2), so a
.sonar file, an MCAP, a rosbag2 or a ROS 1 bag of the sonar topic all become the same stack
of range images. Each statistic is one small function of that stack; ``sonar_stats`` gathers
them into ``SonarStats``: per statistic the mean and the spread over scans (or scan pairs),
which is what the realism tolerance (``within_tolerance``) compares against.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy.ndimage import minimum_filter
from scipy.spatial import cKDTree

from .config import PipelineConfig
from .records import SonarScan

JUMP_M = 0.3  # a range change larger than this is an echo jump, not noise
WINDOW = 7  # beams, the side of the neighbourhood windows
ISOLATION_M = 0.2  # a point with no other point nearer than this is isolated
FAR_BAND_M = (9.0, 15.0)
NOISE_BANDS_M = ((1.5, 3.0), (3.0, 5.0), (5.0, 8.0))
MAD_TO_SIGMA = 1.4826  # robust sigma of a normal distribution from its median absolute deviation


@dataclass(frozen=True)
class BeamGrid:
    """The beam layout of the sonar: W x H beams over fov_h x fov_v degrees (3D-15 defaults)."""

    width: int = 256
    height: int = 64
    fov_h_deg: float = 90.0
    fov_v_deg: float = 40.0


@dataclass(frozen=True)
class RangeImages:
    """S scans as range images (row i = pitch index, column j = yaw index)."""

    ranges: np.ndarray  # (S, H, W) float64 metres, 0 where the beam has no return
    intensity: np.ndarray  # (S, H, W) float64, NaN where there is no return or no intensity
    stamps_ns: np.ndarray  # (S,) int64 header stamps
    points: tuple[np.ndarray, ...]  # S arrays (N_s, 3) float64, the points as read

    @property
    def valid(self) -> np.ndarray:
        return self.ranges > 0


@dataclass(frozen=True)
class Statistic:
    """One statistic of one source: its value (mean over scans or pairs) and their spread."""

    name: str
    value: float
    low: float  # smallest per-scan (per-pair) value
    high: float  # largest
    unit: str = ""


# -- reading -------------------------------------------------------------------------------
def beam_index(points: np.ndarray, grid: BeamGrid) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) driver-frame points -> (N,) rows and (N,) columns of their beams (nearest)."""
    p = np.asarray(points, dtype=np.float64)
    r = np.linalg.norm(p, axis=1)
    yaw = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
    pitch = np.degrees(np.arcsin(np.clip(-p[:, 2] / np.maximum(r, 1e-12), -1.0, 1.0)))
    col = np.rint((yaw + grid.fov_h_deg / 2) / grid.fov_h_deg * (grid.width - 1)).astype(np.int64)
    row = np.rint((pitch + grid.fov_v_deg / 2) / grid.fov_v_deg * (grid.height - 1)).astype(
        np.int64)
    return row, col


def to_range_images(scans: list[SonarScan], grid: BeamGrid = BeamGrid()) -> RangeImages:
    """Scans (any order) -> range images sorted by stamp; points off the grid are left out."""
    scans = sorted(scans, key=lambda s: s.stamp_ns)
    shape = (len(scans), grid.height, grid.width)
    ranges, intensity = np.zeros(shape), np.full(shape, np.nan)
    for k, scan in enumerate(scans):
        points = scan.points.astype(np.float64)
        finite = np.isfinite(points).all(axis=1)
        row, col = beam_index(points[finite], grid)
        on_grid = (row >= 0) & (row < grid.height) & (col >= 0) & (col < grid.width)
        r = np.linalg.norm(points[finite], axis=1)
        ranges[k, row[on_grid], col[on_grid]] = r[on_grid]
        if scan.intensity is not None:
            intensity[k, row[on_grid], col[on_grid]] = scan.intensity[finite][on_grid]
    stamps = np.array([s.stamp_ns for s in scans], dtype=np.int64)
    return RangeImages(ranges, intensity, stamps,
                       tuple(s.points[np.isfinite(s.points).all(axis=1)].astype(np.float64)
                             for s in scans))


def read_range_images(path: Path, cfg: PipelineConfig | None = None,
                      grid: BeamGrid = BeamGrid()) -> RangeImages:
    """The sonar scans of a log (.sonar, .mcap, rosbag2, .bag) as range images.

    ``cfg`` names the sonar topic; by default the native definition for a .sonar file and
    the standard ``uscenes`` definition otherwise.
    """
    from .config import load_pipeline
    from .rosio.reader import read_streams

    path = Path(path)
    if cfg is None:
        cfg = load_pipeline("wlsonar_native" if path.suffix == ".sonar" else "uscenes")
    return to_range_images(read_streams(path, cfg).scans, grid)


# -- statistics: one function per row of the table, each per scan or per scan pair ---------
def return_fraction(images: RangeImages) -> np.ndarray:
    """(S,) fraction of the beams with a return."""
    return images.valid.mean(axis=(1, 2))


def return_after_return(images: RangeImages) -> np.ndarray:
    """(S-1,) P(a beam returns | it returned in the scan before)."""
    v = images.valid
    return (v[1:] & v[:-1]).sum(axis=(1, 2)) / np.maximum(v[:-1].sum(axis=(1, 2)), 1)


def return_after_none(images: RangeImages) -> np.ndarray:
    """(S-1,) P(a beam returns | it had no return in the scan before)."""
    v = images.valid
    return (v[1:] & ~v[:-1]).sum(axis=(1, 2)) / np.maximum((~v[:-1]).sum(axis=(1, 2)), 1)


def full_windows(images: RangeImages, size: int = WINDOW) -> np.ndarray:
    """(S,) fraction of the size x size beam windows (inside the image) whose beams all return."""
    out = []
    for valid in images.valid:
        all_valid = minimum_filter(valid.astype(np.uint8), size=size, mode="constant", cval=0)
        half = size // 2
        out.append(all_valid[half:-half, half:-half].mean())
    return np.array(out)


def _pair_differences(images: RangeImages) -> tuple[np.ndarray, np.ndarray]:
    """(S-1, H, W) range change between consecutive scans (NaN where either has no return)
    and (S-1, H, W) the mean range of the two."""
    r, v = images.ranges, images.valid
    both = v[1:] & v[:-1]
    diff = np.where(both, r[1:] - r[:-1], np.nan)
    mean = np.where(both, 0.5 * (r[1:] + r[:-1]), np.nan)
    return diff, mean


def range_noise(images: RangeImages, band: tuple[float, float]) -> np.ndarray:
    """(S-1,) robust sigma (m) of one beam's range change between scans, at ranges in ``band``.

    Jumps (> JUMP_M) are other echoes, not noise: left out. The median change is taken off
    first (a moving sonar shifts every range a little). The sigma is of the difference of
    two scans; a single scan's noise is this / sqrt(2).
    """
    diff, mean = _pair_differences(images)
    out = []
    for d, m in zip(diff, mean, strict=True):
        x = d[(m >= band[0]) & (m < band[1]) & (np.abs(d) <= JUMP_M)]
        out.append(MAD_TO_SIGMA * np.median(np.abs(x - np.median(x))) if x.size > 20 else np.nan)
    return np.array(out)


def noise_correlation(images: RangeImages, axis: int) -> np.ndarray:
    """(S-1,) correlation of the scan-to-scan range change of a beam with that of its
    neighbour along ``axis`` (0: the next row, 1: the next column); jumps left out."""
    diff, _ = _pair_differences(images)
    out = []
    for d in diff:
        d = np.where(np.abs(d) <= JUMP_M, d - np.nanmedian(d), np.nan)
        a, b = (d[:-1], d[1:]) if axis == 0 else (d[:, :-1], d[:, 1:])
        both = np.isfinite(a) & np.isfinite(b)
        x, y = a[both], b[both]
        usable = x.size > 20 and x.std() > 0 and y.std() > 0
        out.append(np.corrcoef(x, y)[0, 1] if usable else np.nan)
    return np.array(out)


def jump_fraction(images: RangeImages, threshold: float = JUMP_M) -> np.ndarray:
    """(S-1,) fraction of the beams returning in both scans whose range changes > threshold."""
    diff, _ = _pair_differences(images)
    both = np.isfinite(diff)
    return (np.abs(np.nan_to_num(diff)) > threshold).sum(axis=(1, 2)) / np.maximum(
        both.sum(axis=(1, 2)), 1)


def local_median_offsets(ranges: np.ndarray, size: int = WINDOW) -> np.ndarray:
    """(H, W) range minus the median of the returning beams of its size x size window (NaN
    where there is no return; the window is cut at the image border)."""
    r = np.where(ranges > 0, ranges, np.nan)
    half = size // 2
    padded = np.pad(r, half, constant_values=np.nan)
    windows = sliding_window_view(padded, (size, size)).reshape(*r.shape, size * size)
    # Sort puts NaN last: the median of the k finite values of a window is at (k - 1) / 2.
    ordered = np.sort(windows, axis=-1)
    k = np.isfinite(ordered).sum(axis=-1)
    lo = np.take_along_axis(ordered, np.maximum((k - 1) // 2, 0)[..., None], -1)[..., 0]
    hi = np.take_along_axis(ordered, np.maximum(k // 2, 0)[..., None], -1)[..., 0]
    return r - 0.5 * (lo + hi)


def off_median_fractions(images: RangeImages, threshold: float = JUMP_M) -> np.ndarray:
    """(S, 2) fractions of the returning beams more than ``threshold`` in front of (column 0)
    and behind (column 1) the median of their 7 x 7 window."""
    out = []
    for ranges in images.ranges:
        offset = local_median_offsets(ranges)
        n = max(int(np.isfinite(offset).sum()), 1)
        out.append(((offset < -threshold).sum() / n, (offset > threshold).sum() / n))
    return np.array(out)


def isolated_fraction(images: RangeImages, band: tuple[float, float] = FAR_BAND_M,
                      radius: float = ISOLATION_M) -> np.ndarray:
    """(S,) fraction of the points at ranges in ``band`` with no other point of their scan
    within ``radius`` (NaN for a scan without such points)."""
    out = []
    for points in images.points:
        r = np.linalg.norm(points, axis=1)
        far = (r >= band[0]) & (r < band[1])
        if not far.any():
            out.append(np.nan)
            continue
        distance, _ = cKDTree(points).query(points[far], k=2)
        out.append(float((distance[:, 1] > radius).mean()))
    return np.array(out)


def scan_intervals_ms(images: RangeImages) -> np.ndarray:
    """Time between consecutive scans in ms; a gap of more than 1.5 median intervals is a
    scan the recorder lost (a fault of the log, not of the sensor's timing): left out."""
    intervals = np.diff(images.stamps_ns) / 1e6
    if intervals.size == 0:
        return intervals
    return intervals[intervals <= 1.5 * np.median(intervals)]


def intensity_values(images: RangeImages) -> np.ndarray:
    """(K,) every intensity of every returning beam (empty if the source has none)."""
    values = images.intensity[images.valid]
    return values[np.isfinite(values)]


# -- the table -----------------------------------------------------------------------------
def _stat(name: str, per: np.ndarray, unit: str = "", scale: float = 1.0) -> Statistic:
    per = np.asarray(per, dtype=np.float64) * scale
    per = per[np.isfinite(per)]
    if per.size == 0:
        return Statistic(name, np.nan, np.nan, np.nan, unit)
    return Statistic(name, float(per.mean()), float(per.min()), float(per.max()), unit)


def sonar_stats(images: RangeImages) -> list[Statistic]:
    """Every statistic of the realism table for one source, in the table's order."""
    off = off_median_fractions(images)
    stats = [
        _stat("beams with a return", return_fraction(images), "%", 100),
        _stat("P(return | returned last scan)", return_after_return(images)),
        _stat("P(return | no return last scan)", return_after_none(images)),
        _stat("fully valid 7x7 beam windows", full_windows(images), "%", 100),
    ]
    stats += [_stat(f"range noise {lo:g}-{hi:g} m (robust sigma)", range_noise(images, (lo, hi)),
                    "mm", 1000) for lo, hi in NOISE_BANDS_M]
    stats += [
        _stat("noise correlation, neighbouring rows", noise_correlation(images, 0)),
        _stat("noise correlation, neighbouring columns", noise_correlation(images, 1)),
        _stat("beams whose range jumps > 0.3 m", jump_fraction(images), "%", 100),
        _stat("beams > 0.3 m in front of 7x7 median", off[:, 0], "%", 100),
        _stat("beams > 0.3 m behind 7x7 median", off[:, 1], "%", 100),
        _stat("isolated points at 9-15 m", isolated_fraction(images), "%", 100),
    ]
    intervals = scan_intervals_ms(images)
    stats += [_stat("scan interval mean", intervals, "ms"),
              Statistic("scan interval std", float(intervals.std()) if intervals.size else np.nan,
                        np.nan, np.nan, "ms")]
    stats += _intensity_stats(images)
    return stats


def _intensity_stats(images: RangeImages) -> list[Statistic]:
    """Median and 99.9th percentile (the top of the scale) of the intensity, over all scans."""
    rows = []
    for name, q in (("intensity median", 50.0), ("intensity max (99.9th percentile)", 99.9)):
        per = [np.percentile(v, q) if (v := i[np.isfinite(i)]).size else np.nan
               for i in images.intensity]
        rows.append(_stat(name, np.array(per)))
    values = intensity_values(images)
    rows.append(Statistic("intensity min", float(values.min()) if values.size else np.nan,
                          np.nan, np.nan))
    return rows


def tolerance(real: Statistic, relative: float = 0.25) -> tuple[float, float]:
    """The interval a simulated value must fall in: +-25 % of the real value, or the real
    scans' own spread, whichever is wider."""
    lo, hi = real.value * (1 - relative), real.value * (1 + relative)
    lo, hi = min(lo, hi), max(lo, hi)
    if np.isfinite(real.low):
        lo, hi = min(lo, real.low), max(hi, real.high)
    return lo, hi


def within_tolerance(real: Statistic, sim: Statistic) -> bool:
    lo, hi = tolerance(real)
    return bool(lo <= sim.value <= hi)
