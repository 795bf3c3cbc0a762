"""Static and dynamic transforms of a log: /tf_static de-duplicated and completed from the
pipeline definition, and ``T_world_base`` poses from the /tf chain (``pose_type = "tf"``).
"""

from __future__ import annotations

import logging

import numpy as np

from ..config import PipelineConfig
from ..geometry import make_transform, rpy_to_quat, split_transform
from ..records import PoseSample, Transform, tf2_frame_id

log = logging.getLogger(__name__)


def unique_static(static: list[Transform], problems: list[str]) -> list[Transform]:
    """One transform per (parent, child): /tf_static is latched and often repeated."""
    unique: dict[tuple[str, str], Transform] = {}
    for transform in static:
        key = (transform.parent, transform.child)
        first = unique.setdefault(key, transform)
        if first is not transform and not (
                np.allclose(first.translation, transform.translation)
                and np.allclose(first.rotation, transform.rotation)):
            problems.append(f"/tf_static has differing transforms {key[0]} -> {key[1]}; "
                            "kept the first")
    return list(unique.values())


def complete_static(static: list[Transform], cfg: PipelineConfig) -> list[Transform]:
    """Add the definition's ``static_transforms`` for the frame pairs the log does not have."""
    have = {(t.parent, t.child) for t in static}
    out = list(static)
    for item in cfg.static_transforms:
        parent, child = tf2_frame_id(item.parent), tf2_frame_id(item.child)
        if (parent, child) not in have:
            roll, pitch, yaw = np.radians(np.asarray(item.rpy_deg, dtype=np.float64))
            out.append(Transform(0, parent, child,
                                 np.asarray(item.translation, dtype=np.float64),
                                 rpy_to_quat(roll, pitch, yaw)))
            log.info("static transform %s -> %s from the pipeline definition", parent, child)
    return out


def poses_from_tf(dynamic: list[tuple[Transform, int]], static: list[Transform], world: str,
                  base: str, problems: list[str]) -> list[PoseSample]:
    """``T_world_base`` samples from the TF tree: the chain world -> ... -> base.

    Static links are constant; the chain's dynamic links are combined at the stamps they share
    (drivers publish a chain's dynamic links together). No interpolation here: the aligner
    interpolates poses. ``dynamic`` holds (transform, log time of its message).
    """
    chain = _tf_chain(dynamic, static, world, base)
    if chain is None:
        problems.append(f"no TF chain {world} -> {base} in /tf and /tf_static: no poses")
        return []
    fixed = {(t.parent, t.child): make_transform(t.translation, t.rotation) for t in static}
    series = {link: _link_samples(dynamic, link) for link in chain if link not in fixed}
    if not series:
        problems.append(f"the TF chain {world} -> {base} is all static: no poses")
        return []
    stamps = sorted(set.intersection(*(set(samples) for samples in series.values())))
    if not stamps:
        problems.append(f"the dynamic links of the TF chain {world} -> {base} share no stamp: "
                        "no poses")
    poses = []
    for stamp in stamps:
        T_world_base, log_time = np.eye(4), 0
        for link in chain:
            if link in fixed:
                T_link = fixed[link]
            else:
                T_link, link_log_time = series[link][stamp]
                log_time = max(log_time, link_log_time)
            T_world_base = T_world_base @ T_link
        translation, rotation = split_transform(T_world_base)
        poses.append(PoseSample(stamp, log_time, world, base, translation, rotation))
    return poses


def tf_cycle(links: list[tuple[str, str]]) -> list[str] | None:
    """The frames of a cycle in the (parent, child) links, closed (``[a, b, a]``), or None.

    tf2 needs a tree: a cycle makes every lookup through it fail (or loop), whatever frame the
    pipeline asks for, so it is refused where it is found, naming its frames.
    """
    children: dict[str, set[str]] = {}
    for parent, child in links:
        children.setdefault(parent, set()).add(child)
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(frame: str) -> list[str] | None:
        state[frame] = 1
        path.append(frame)
        for child in sorted(children.get(frame, ())):
            if state.get(child) == 1:
                return [*path[path.index(child):], child]
            if child not in state and (found := visit(child)) is not None:
                return found
        path.pop()
        state[frame] = 2
        return None

    for frame in sorted(children):
        if frame not in state and (found := visit(frame)) is not None:
            return found
    return None


def _link_samples(dynamic: list[tuple[Transform, int]],
                  link: tuple[str, str]) -> dict[int, tuple[np.ndarray, int]]:
    """stamp -> (T_parent_child (4, 4), log time) of one dynamic TF link (first per stamp)."""
    samples: dict[int, tuple[np.ndarray, int]] = {}
    for transform, log_time in dynamic:
        if (transform.parent, transform.child) == link and transform.stamp_ns not in samples:
            samples[transform.stamp_ns] = (
                make_transform(transform.translation, transform.rotation), log_time)
    return samples


def _tf_chain(dynamic: list[tuple[Transform, int]], static: list[Transform], world: str,
              base: str) -> list[tuple[str, str]] | None:
    """Links (parent, child) from ``world`` down to ``base``, or None when not connected."""
    parent_of = {t.child: t.parent for t, _ in dynamic}
    parent_of.update({t.child: t.parent for t in static})
    chain, frame = [], base
    while frame != world:
        parent = parent_of.get(frame)
        if parent is None or len(chain) > len(parent_of):
            return None
        chain.append((parent, frame))
        frame = parent
    return chain[::-1]
