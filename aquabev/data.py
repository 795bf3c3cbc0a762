"""Training and evaluation data from ``build-targets`` shards.

``ShardDataset`` serves frames of one or more sessions (``<root>/session_NN``) as samples:

    image     (3, H, W) uint8   RGB, resized to the config's input size (normalised in the model)
    occupied  (X, Y)    bool    target: occupied cells (everything else is free or unknown)
    observed  (X, Y)    bool    observation mask M (occupied or observed free)
    visible   (X, Y)    bool    camera-visible mask V
    camera_K  (3, 3)    float32 intrinsics at the model's input size (``aquabev.geometry``)
    T_ref_camera (4, 4) float32 camera optical frame -> BEV reference frame
    session, row        int64   identity of the frame (row of the session's store)

Distortion is removed here: an image of a distorted camera is undistorted to its own K with
one cached ``cv2.remap`` per camera (at the decoded size, before the resize), so every
projection in the models is the plain pinhole, the one the visible mask was computed with.

It opens the stores itself in every process (``TargetsReader`` is never pickled into loader
workers) and fetches a batch with one ``read_block`` per run of consecutive rows: batches from
``BlockShuffleSampler`` consist of runs of consecutive frames, so reads are fast.

Augmentation: the BEV flip (``flip_prob``) mirrors the image horizontally together with the
lateral BEV axis (grid index j -> Y - 1 - j) of target and masks, and the geometry with them
(``geometry.flip_geometry``); it needs a grid symmetric about y = 0. MixUp is batch-level
(``mixup``), applied in the training loop; for models that use the geometry it only mixes
frames of equal geometry (``geometry_partners``).
"""

from __future__ import annotations

import itertools
import logging
import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from uscenes_tools.config import GridConfig, PolarConfig
from uscenes_tools.errors import ConfigError, FormatError
from uscenes_tools.sessions import session_dirname
from uscenes_tools.store import TargetsBlock, TargetsReader
from uscenes_tools.targets_format import OCCUPIED

from .camera import Lens, Undistorter, decode_resized, flip_geometry, rescale_intrinsics
from .geometry import CameraGeometry

log = logging.getLogger(__name__)

def check_flip_symmetric(grid: GridConfig) -> None:
    """The BEV flip maps y -> -y by reversing the j axis: only exact when the grid is
    symmetric about y = 0."""
    if not math.isclose(grid.y_min, -grid.y_max, abs_tol=1e-9):
        raise ConfigError(f"data.flip_prob > 0 needs a grid symmetric about y = 0; got y in "
                          f"[{grid.y_min}, {grid.y_max}): set data.flip_prob = 0")


@dataclass(frozen=True)
class SessionInfo:
    session: int
    path: Path
    num_frames: int


class ShardDataset(Dataset):
    """Frames of ``sessions`` under ``root`` (see the module docstring for the sample)."""

    def __init__(self, root: Path, sessions: Sequence[int], image_size: tuple[int, int],
                 flip_prob: float = 0.0) -> None:
        self.root = Path(root)
        self.image_size = tuple(image_size)
        self.flip_prob = flip_prob
        readers = [self._open(s) for s in sessions]
        self.sessions = [SessionInfo(r.session, r.path, len(r)) for r in readers]
        self.grid, self.polar, self.sector = _common_geometry(readers)
        if flip_prob > 0:
            check_flip_symmetric(self.grid)
        self.offsets = np.cumsum([0, *(s.num_frames for s in self.sessions)])
        self._readers: dict[int, TargetsReader] = {k: r for k, r in enumerate(readers)}
        self._pid = os.getpid()
        self._undistort = Undistorter()

    def _open(self, session: int) -> TargetsReader:
        path = self.root / session_dirname(session)
        if not path.is_dir():
            raise FormatError(f"{path}: session {session} has no targets; build them with "
                              f"`uscenes-tools build-targets --session {session} --out {self.root}`")
        reader = TargetsReader(path)
        if reader.session != session:
            raise FormatError(f"{path}: store says session {reader.session}, expected {session}")
        return reader

    def __getstate__(self) -> dict:
        # Readers hold zarr handles and caches: every worker opens its own.
        return {**self.__dict__, "_readers": {}}

    def reader(self, k: int) -> TargetsReader:
        """The store of the k-th session, opened once per process."""
        if self._pid != os.getpid():
            self._readers, self._pid = {}, os.getpid()
        if k not in self._readers:
            self._readers[k] = TargetsReader(self.sessions[k].path)
        return self._readers[k]

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def locate(self, index: int) -> tuple[int, int]:
        """Dataset index -> (session position k, row in that session's store)."""
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range [0, {len(self)})")
        k = int(np.searchsorted(self.offsets, index, side="right") - 1)
        return k, int(index - self.offsets[k])

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return self.__getitems__([index])[0]

    def __getitems__(self, indices: Sequence[int]) -> list[dict[str, torch.Tensor]]:
        """A batch: one ``read_block`` per run of consecutive rows, samples in input order."""
        samples: dict[int, dict[str, torch.Tensor]] = {}
        for k, start, stop in _runs([self.locate(int(i)) for i in indices]):
            block = self.reader(k).read_block(start, stop)
            for offset in range(len(block)):
                samples[int(self.offsets[k]) + start + offset] = self._sample(k, block, offset)
        return [samples[int(i)] for i in indices]

    def _sample(self, k: int, block: TargetsBlock, offset: int) -> dict[str, torch.Tensor]:
        stored_wh = (int(block.rgb_width[offset]), int(block.rgb_height[offset]))
        lens = Lens(block.camera_K[offset], block.camera_D[offset],
                    self.reader(k).camera_distortion_model[block.start + offset])
        image = decode_resized(block.rgb(offset), block.rgb_encoding[offset], *stored_wh, self.image_size,
                               lens, self._undistort)
        K = rescale_intrinsics(lens.K, stored_wh, (self.image_size[1], self.image_size[0]))
        T = block.T_ref_camera[offset]
        occupied = block.grid[offset] == OCCUPIED
        observed, visible = block.observed[offset], block.visible[offset]
        if self.flip_prob > 0 and float(torch.rand(())) < self.flip_prob:
            image, occupied, observed, visible = bev_flip(image, occupied, observed, visible)
            K, T = flip_geometry(K, T, self.image_size[1])
        return {
            "camera_K": torch.from_numpy(K.astype(np.float32)),
            "T_ref_camera": torch.from_numpy(np.asarray(T, dtype=np.float32)),
            "image": torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))),
            "occupied": torch.from_numpy(np.ascontiguousarray(occupied)),
            "observed": torch.from_numpy(np.ascontiguousarray(observed)),
            "visible": torch.from_numpy(np.ascontiguousarray(visible)),
            "session": torch.tensor(self.sessions[k].session),
            "row": torch.tensor(block.start + offset),
        }

    def iter_targets(self) -> Iterator[TargetsBlock]:
        """Every frame's targets, one whole shard at a time (no image decoding)."""
        for k in range(len(self.sessions)):
            reader = self.reader(k)
            for start, stop in reader.shard_ranges():
                yield reader.read_block(start, stop)


def bev_flip(image: np.ndarray, *grids: np.ndarray) -> tuple[np.ndarray, ...]:
    """Mirror left/right: image ``(H, W, 3)`` along W, each ``(X, Y)`` grid along Y.

    Image column u and BEV column j both run right-to-left after the flip: a structure on the
    left (large j, positive y) moves to the right in both.
    """
    return (image[:, ::-1], *(g[:, ::-1] for g in grids))


def _runs(located: Sequence[tuple[int, int]]) -> Iterator[tuple[int, int, int]]:
    """(session k, row) pairs -> ``(k, start, stop)`` runs of consecutive rows (sorted, unique)."""
    pairs = sorted(set(located))
    start = 0
    for n in range(1, len(pairs) + 1):
        if n == len(pairs) or pairs[n] != (pairs[n - 1][0], pairs[n - 1][1] + 1):
            yield pairs[start][0], pairs[start][1], pairs[n - 1][1] + 1
            start = n


def _common_geometry(readers: Sequence[TargetsReader]) -> tuple[GridConfig, PolarConfig, np.ndarray]:
    if not readers:
        raise ConfigError("no sessions given")
    first = readers[0]
    for r in readers[1:]:
        if r.grid != first.grid or r.polar != first.polar:
            raise FormatError(f"{r.path}: grid/polar {r.grid}, {r.polar} differ from {first.path}: "
                              "sessions of one dataset must share the BEV geometry")
    return first.grid, first.polar, first.sector


class BlockShuffleSampler(Sampler[list[int]]):
    """Batches for training: runs of ``block_size`` consecutive frames in shuffled order.

    Blocks never cross a session boundary; the block order is reshuffled every epoch
    (``set_epoch``) from ``seed``. Under DDP, rank r takes every ``world_size``-th batch of the
    same order. Batches are cut from the stream of blocks, so a batch holds
    ``~batch_size / block_size`` runs (one store read each) from different scenes.
    """

    def __init__(self, offsets: Sequence[int], batch_size: int, block_size: int, seed: int = 0,
                 rank: int = 0, world_size: int = 1, max_batches: int = 0) -> None:
        self.blocks = [(lo, min(lo + block_size, hi)) for lo, hi in itertools.pairwise(offsets)
                       for lo in range(int(lo), int(hi), block_size)]
        self.batch_size, self.seed, self.epoch = batch_size, seed, 0
        self.rank, self.world_size, self.max_batches = rank, world_size, max_batches

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _batches(self) -> list[list[int]]:
        rng = np.random.default_rng((self.seed, self.epoch))
        order = rng.permutation(len(self.blocks))
        stream = [i for b in order for i in range(*self.blocks[b])]
        whole = len(stream) // self.batch_size  # drop the last partial batch
        batches = [stream[n * self.batch_size:(n + 1) * self.batch_size] for n in range(whole)]
        batches = batches[: len(batches) - len(batches) % self.world_size][self.rank::self.world_size]
        return batches[: self.max_batches] if self.max_batches else batches

    def __iter__(self) -> Iterator[list[int]]:
        yield from self._batches()

    def __len__(self) -> int:
        whole = sum(hi - lo for lo, hi in self.blocks) // self.batch_size
        per_rank = whole // self.world_size
        return min(per_rank, self.max_batches) if self.max_batches else per_rank


def sequential_batches(indices: Sequence[int], batch_size: int) -> list[list[int]]:
    """Evaluation batches in order (consecutive rows stay together, so reads are blocks)."""
    return [list(indices[n:n + batch_size]) for n in range(0, len(indices), batch_size)]


def strided_subset(length: int, max_frames: int) -> list[int]:
    """All indices, or ``max_frames`` evenly spread ones (a cheaper validation pass)."""
    if not max_frames or max_frames >= length:
        return list(range(length))
    return sorted({int(i) for i in np.linspace(0, length - 1, max_frames)})


@dataclass(frozen=True)
class TrainBatch:
    """A training batch on the device. Float masks: MixUp makes them soft."""

    images: torch.Tensor  # (B, 3, H, W) float in [0, 255]
    target: torch.Tensor  # (B, X, Y) float occupancy in [0, 1]
    weight: torch.Tensor  # (B, X, Y) float observation weight (M, soft under MixUp)
    visible: torch.Tensor  # (B, X, Y) float
    geometry: CameraGeometry  # per frame, at the input size (after the flip)


def batch_geometry(batch: dict[str, torch.Tensor], device: torch.device) -> CameraGeometry:
    """The ``CameraGeometry`` of a loaded batch, on ``device``."""
    return CameraGeometry(batch["camera_K"], batch["T_ref_camera"]).to(device)


def to_train_batch(batch: dict[str, torch.Tensor], device: torch.device) -> TrainBatch:
    return TrainBatch(
        images=batch["image"].to(device, non_blocking=True).float(),
        target=batch["occupied"].to(device, non_blocking=True).float(),
        weight=batch["observed"].to(device, non_blocking=True).float(),
        visible=batch["visible"].to(device, non_blocking=True).float(),
        geometry=batch_geometry(batch, device),
    )


def geometry_partners(geometry: CameraGeometry, rng: np.random.Generator, tol: float = 1e-4) -> torch.Tensor:
    """MixUp partners among frames of equal geometry: a random permutation within every group
    of frames whose K and T_ref_camera agree (to ``tol``); a frame alone in its group is its
    own partner (mixing it with itself leaves it unchanged).

    A blend of two images seen through different cameras has no single right geometry, so
    projection-based models only mix frames that share one (a rig's camera is fixed, but the
    BEV flip changes the geometry, so flipped frames mix with flipped frames)."""
    keys = torch.cat([geometry.K.flatten(1), geometry.T_ref_camera.flatten(1)], dim=1).cpu().double()
    keys = np.round(keys.numpy() / tol).astype(np.int64)
    partner = np.arange(len(keys))
    _, group = np.unique(keys, axis=0, return_inverse=True)
    for g in np.unique(group):
        members = np.flatnonzero(group == g)
        partner[members] = members[rng.permutation(len(members))]
    return torch.from_numpy(partner).to(geometry.K.device)


def photometric_jitter(images: torch.Tensor, strength: float, generator: torch.Generator) -> torch.Tensor:
    """Random water per image (domain randomisation): ``(B, 3, H, W)`` float in [0, 255].

    Uneven lamp light (``lamp_light``), a veil of a random colour blended in (backscatter /
    turbidity, up to ``0.6 strength``), random per-channel gains (attenuation colour), a random
    gamma (exposure curve) and read noise. Dives differ in exactly these ways, and a model
    trained from scratch on a few of them otherwise keys on their colour. Geometry, and so the
    targets, are untouched.
    """
    if strength <= 0:
        return images
    b, dev = images.shape[0], images.device
    rand = lambda *shape: torch.rand(*shape, generator=generator).to(dev)  # noqa: E731
    veil = rand(b, 1, 1, 1) * 0.6 * strength
    veil_colour = rand(b, 3, 1, 1) * 255.0
    gains = torch.exp((rand(b, 3, 1, 1) - 0.5) * 0.6 * strength)
    gamma = torch.exp((rand(b, 1, 1, 1) - 0.5) * 0.6 * strength)
    light = lamp_light(b, images.shape[-2:], strength, rand)
    x = ((1 - veil) * images * light + veil * veil_colour) * gains
    x = 255.0 * (x.clamp(0, 255) / 255.0) ** gamma
    # Read noise on the resized image: resizing 640 x 360 to the model's input averages tens of
    # pixels, so a few grey levels is already a noisy camera.
    noise = torch.randn(images.shape, generator=generator).to(dev) * (rand(b, 1, 1, 1) * 2.0 * strength)
    return (x + noise).clamp(0, 255)


def lamp_light(batch: int, size: tuple[int, int], strength: float, rand) -> torch.Tensor:
    """``(B, 1, H, W)`` multiplicative illumination of an ROV's lamps at dusk: a Gaussian hotspot
    at a random point (mostly in the lower half, where the lit seabed is) over a floor of
    ambient light between ``1 - 0.8 strength`` and 1. Sunlit dives are evenly lit, lamp-lit
    ones are bright in the middle and dark at the edges; without this the model learns the
    former's brightness layout as geometry."""
    h, w = size
    cx, cy = (rand(batch, 1, 1, 1) - 0.5), rand(batch, 1, 1, 1) * 0.9 - 0.2
    rows = torch.linspace(-1.0, 1.0, h, device=cx.device).view(1, 1, h, 1)
    cols = torch.linspace(-1.0, 1.0, w, device=cx.device).view(1, 1, 1, w)
    width = 0.3 + rand(batch, 1, 1, 1) * 0.9
    floor = 1.0 - rand(batch, 1, 1, 1) * 0.8 * min(strength, 1.0)
    spot = torch.exp(-((cols - cx) ** 2 + (rows - cy) ** 2) / (2 * width ** 2))
    light = floor + (1 - floor) * spot
    return light / light.amax(dim=(2, 3), keepdim=True)


def mixup(batch: TrainBatch, lam: float, partner: torch.Tensor) -> TrainBatch:
    """MixUp of frame b with frame ``partner[b]`` at weight ``lam``, consistently:

    image ``lam a + (1 - lam) b``; observation weight ``w = lam M_a + (1 - lam) M_b``; target
    ``(lam M_a y_a + (1 - lam) M_b y_b) / w`` so that ``w * BCE(p, target)`` equals
    ``lam M_a BCE(p, y_a) + (1 - lam) M_b BCE(p, y_b)`` exactly (BCE is linear in the target).
    """
    other = lambda t: t[partner]  # noqa: E731
    weight = lam * batch.weight + (1 - lam) * other(batch.weight)
    mixed_target = lam * batch.weight * batch.target + (1 - lam) * other(batch.weight) * other(batch.target)
    target = torch.where(weight > 0, mixed_target / weight.clamp(min=1e-12), torch.zeros_like(weight))
    return TrainBatch(
        images=lam * batch.images + (1 - lam) * other(batch.images),
        target=target, weight=weight,
        visible=lam * batch.visible + (1 - lam) * other(batch.visible),
        geometry=batch.geometry,  # the frame's own: equal to its partner's where that matters
    )
