"""The image-shuffle test: does the model read the image it is given?

Every frame keeps its targets but gets the image of a frame from *another scene* of its
session (the frame at the same relative position in the next scene, cyclically). Neighbouring
frames of one scene look alike and have similar targets, so swapping within a scene would let
them stand in for each other; another scene is another place. A model that reads the image
must lose when its image is wrong; the prior (one map for every frame) loses exactly nothing.
A session of one scene has no other scene: there each frame gets the frame half the session
away, and the result says so (``pairing``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from uscenes_tools.errors import ConfigError

from .data import ShardDataset

OTHER_SCENE, HALF_SESSION = "other scene", "half a session away (one scene)"


def shuffle_partners(scenes: Sequence[str]) -> tuple[np.ndarray, str]:
    """``scenes[row]`` (one label per row of a session) -> (for every row the row whose image it
    gets, how they were paired): ``other_scene_partners`` where the session has two scenes or
    more, else the frame half the session away (cyclically)."""
    if len(set(scenes)) >= 2:
        return other_scene_partners(scenes), OTHER_SCENE
    n = len(scenes)
    if n < 2:
        raise ConfigError(f"the image-shuffle test needs two frames or more; the session has {n}")
    return (np.arange(n) + n // 2) % n, HALF_SESSION


def other_scene_partners(scenes: Sequence[str]) -> np.ndarray:
    """``scenes[row]`` -> for every row the frame at the same relative position in the next
    scene (scenes in order of first appearance; the last one's partner is the first)."""
    order = list(dict.fromkeys(scenes))
    if len(order) < 2:
        raise ConfigError(f"a session of one scene ({', '.join(order) or 'none'}) has no other scene")
    rows = {scene: np.flatnonzero(np.asarray(scenes) == scene) for scene in order}
    partners = np.empty(len(scenes), np.int64)
    for k, scene in enumerate(order):
        own, other = rows[scene], rows[order[(k + 1) % len(order)]]
        position = (np.arange(len(own)) * len(other)) // len(own)
        partners[own] = other[position]
    return partners


def dataset_partners(dataset: ShardDataset) -> tuple[np.ndarray, str]:
    """``shuffle_partners`` for every session of ``dataset``, as dataset indices, and the
    pairing (``OTHER_SCENE`` only if every session had another scene)."""
    parts, pairings = [], set()
    for k in range(len(dataset.sessions)):
        scenes = dataset.reader(k).index.column("scene").to_pylist()
        partners, pairing = shuffle_partners(scenes)
        parts.append(partners + int(dataset.offsets[k]))
        pairings.add(pairing)
    return np.concatenate(parts), HALF_SESSION if HALF_SESSION in pairings else OTHER_SCENE


class ImageSwapDataset(Dataset):
    """``dataset``'s samples with the image of frame ``partners[i]`` in place of frame i's own."""

    def __init__(self, dataset: ShardDataset, partners: np.ndarray) -> None:
        if len(partners) != len(dataset):
            raise ValueError(f"{len(partners)} partners for {len(dataset)} frames")
        self.dataset, self.partners = dataset, np.asarray(partners, np.int64)
        self.grid, self.sector = dataset.grid, dataset.sector

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return self.__getitems__([index])[0]

    def __getitems__(self, indices: Sequence[int]) -> list[dict[str, torch.Tensor]]:
        own = self.dataset.__getitems__(indices)
        images = self.dataset.__getitems__([int(self.partners[int(i)]) for i in indices])
        return [{**sample, "image": other["image"]} for sample, other in zip(own, images, strict=True)]
