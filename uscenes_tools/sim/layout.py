"""Scene layout: which structures stand where, around the planned path.

Every scene has a focus that fits its trajectory (a pier of pilings, a quay wall or a wreck
beside a transect; a piling cluster, a rock pile or a wreck in the middle of an orbit; a
wall or a wreck at the end of an approach), plus clutter: rocks, reef mounds and the odd
piling. Tall structures keep clear of the corridor the vehicle flies through; low rocks and
mounds may lie under it (the vehicle climbs over them, see ``trajectory.follow_terrain``).

A ``StructureSpec`` is JSON-able (it goes into the truth file) and is turned into a mesh by
``world.build_world``. Footprints are capsules (segment + radius) in the horizontal plane.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from .trajectory import PathPlan

STRUCTURE_KINDS = ("seabed", "piling", "quay_wall", "rock", "hull", "mound")
CORRIDOR_CLEARANCE = 1.3  # m between a tall structure's footprint and the path
LOW_ROCK_HEIGHT = 0.7  # m: rocks up to this tall may lie under the path


@dataclass(frozen=True)
class StructureSpec:
    """One structure. ``center`` is (x, y) on the seabed; ``size`` depends on ``kind``:

    piling (radius, height above seabed); quay_wall (length, thickness, height); rock
    (radius x, radius y, radius z); hull (length, beam, depth); mound (height, sigma).
    """

    id: int
    kind: str
    center: tuple[float, float]
    yaw: float
    size: tuple[float, ...]
    extra: dict[str, float] = field(default_factory=dict)  # heel, burial, lean, ...

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def footprint(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Capsule (p0 (2,), p1 (2,), radius) covering the structure seen from above."""
        c = np.asarray(self.center, dtype=np.float64)
        axis = np.array([np.cos(self.yaw), np.sin(self.yaw)])
        if self.kind == "quay_wall":
            half = 0.5 * self.size[0] * axis
            return c - half, c + half, 0.5 * self.size[1]
        if self.kind == "hull":
            half = 0.5 * max(self.size[0] - self.size[1], 0.0) * axis
            return c - half, c + half, 0.5 * self.size[1] + 0.3
        if self.kind == "rock":
            return c, c, max(self.size[0], self.size[1])
        if self.kind == "mound":
            return c, c, 2.0 * self.size[1]
        return c, c, self.size[0]

    @property
    def is_low(self) -> bool:
        """Low enough to fly over (rocks below LOW_ROCK_HEIGHT, mounds)."""
        if self.kind == "mound":
            return True
        return self.kind == "rock" and 1.4 * self.size[2] <= LOW_ROCK_HEIGHT


@dataclass(frozen=True)
class SceneLayout:
    plan: PathPlan
    structures: tuple[StructureSpec, ...]
    focus: str  # pier, quay, wreck, piling_cluster, rock_pile


def capsule_distance(points: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """(N,) distance of (N, 2) points to the segment p0-p1."""
    d = p1 - p0
    length2 = float(d @ d)
    s = np.zeros(points.shape[0]) if length2 == 0 else np.clip((points - p0) @ d / length2, 0, 1)
    return np.linalg.norm(points - (p0 + s[:, None] * d), axis=1)


class _Placer:
    """Collects structures, rejecting tall ones that block the path or overlap others.

    Builders make specs with ``id=0``; the placer numbers them 1, 2, ... (0 is the seabed).
    """

    def __init__(self, plan: PathPlan, seconds: float) -> None:
        self.path = plan.xy[plan.in_scene(seconds)][::10]
        self.specs: list[StructureSpec] = []

    def clear_of_path(self, spec: StructureSpec, clearance: float = CORRIDOR_CLEARANCE) -> bool:
        p0, p1, r = spec.footprint()
        return bool(capsule_distance(self.path, p0, p1).min() > r + clearance)

    def clear_of_others(self, spec: StructureSpec, gap: float = 0.3) -> bool:
        p0, p1, r = spec.footprint()
        for other in self.specs:
            if other.is_low:
                continue
            q0, q1, s = other.footprint()
            samples = np.linspace(q0, q1, 8)
            if capsule_distance(samples, p0, p1).min() < r + s + gap:
                return False
        return True

    def fits(self, spec: StructureSpec) -> bool:
        return spec.is_low or (self.clear_of_path(spec) and self.clear_of_others(spec))

    def add(self, spec: StructureSpec, must: bool = False) -> bool:
        if not (must or self.fits(spec)):
            return False
        self.specs.append(replace(spec, id=len(self.specs) + 1))
        return True


def plan_layout(plan: PathPlan, rng: np.random.Generator, seconds: float) -> SceneLayout:
    """Focus structure(s) for the plan's kind, then clutter; ids 1.. in placement order."""
    placer = _Placer(plan, seconds)
    focus = _place_focus(placer, plan, rng)
    _place_clutter(placer, plan, rng, seconds)
    return SceneLayout(plan, tuple(placer.specs), focus)


def _place_focus(placer: _Placer, plan: PathPlan, rng: np.random.Generator) -> str:
    half_len, half_wid = plan.focus_extent
    if plan.kind == "orbit":
        focus = str(rng.choice(["piling_cluster", "rock_pile", "wreck"]))
        if focus == "wreck":
            placer.add(_hull(rng, plan.focus_xy, plan.focus_axis, 2 * half_len + 1.0,
                             2 * half_wid + 0.6), must=True)
        elif focus == "piling_cluster":
            _piling_cluster(placer, rng, plan.focus_xy, plan.focus_axis, half_len, half_wid)
        else:
            _rock_pile(placer, rng, plan.focus_xy, plan.focus_axis, half_len, half_wid)
        return focus
    if plan.kind == "approach":
        # The plan's focus point is where the vehicle stops; the face of the structure is
        # there, so its centre lies further along the approach heading (= minus its normal).
        focus = str(rng.choice(["quay", "wreck"]))
        normal = _unit(plan.focus_axis + np.pi / 2)
        if focus == "quay":
            spec = _wall(rng, plan.focus_xy - 0.6 * normal, plan.focus_axis)
        else:
            beam = rng.uniform(3.0, 4.5)
            spec = _hull(rng, plan.focus_xy - 0.5 * beam * normal, plan.focus_axis,
                         rng.uniform(9.0, 14.0), beam)
        placer.add(spec, must=True)
        return focus
    focus = str(rng.choice(["pier", "quay", "wreck"]))
    _beside_transect(placer, rng, plan, focus)
    return focus


def _beside_transect(placer: _Placer, rng: np.random.Generator, plan: PathPlan,
                     focus: str) -> None:
    """A pier, quay wall or wreck parallel to a transect, moved out until it is clear."""
    axis = plan.focus_axis
    side = _unit(axis + np.pi / 2)
    side *= np.sign(side @ (plan.focus_xy - plan.xy[np.searchsorted(plan.times_s, 0.0)])) or 1.0
    if focus == "pier":
        group = _pier(rng, axis, side)
    elif focus == "quay":
        group = [_wall(rng, np.zeros(2), axis)]
    else:
        group = [_hull(rng, np.zeros(2), axis + rng.uniform(-0.4, 0.4), rng.uniform(9.0, 14.0),
                       rng.uniform(3.0, 4.5))]
    for push in np.arange(0.0, 8.0, 0.5):
        offset = plan.focus_xy + push * side
        moved = [_moved(spec, offset) for spec in group]
        if all(placer.fits(spec) for spec in moved):
            break
    for spec in moved:
        placer.add(spec, must=True)


def _moved(spec: StructureSpec, offset: np.ndarray) -> StructureSpec:
    return replace(spec, center=(spec.center[0] + float(offset[0]),
                                 spec.center[1] + float(offset[1])))


def _piling_spec(rng: np.random.Generator, xy: np.ndarray,
                 radius: float | None = None) -> StructureSpec:
    r = float(radius if radius is not None else rng.uniform(0.15, 0.35))
    lean = rng.normal(0.0, 0.02, 2)
    return StructureSpec(0, "piling", (float(xy[0]), float(xy[1])), 0.0,
                         (r, float(rng.uniform(7.0, 10.0))),
                         {"lean_x": float(lean[0]), "lean_y": float(lean[1])})


def _pier(rng: np.random.Generator, axis: float, side: np.ndarray) -> list[StructureSpec]:
    """One or two rows of 5-9 pilings along ``axis``, 2-3 m apart, around the origin."""
    direction = _unit(axis)
    spacing, count = rng.uniform(2.0, 3.0), int(rng.integers(5, 10))
    radius = rng.uniform(0.18, 0.32)
    rows = 1 if rng.random() < 0.5 else 2
    specs = []
    for row in range(rows):
        for k in range(count):
            xy = (k - (count - 1) / 2) * spacing * direction + row * 3.0 * side
            specs.append(_piling_spec(rng, xy + rng.normal(0, 0.08, 2),
                                      radius * rng.uniform(0.9, 1.1)))
    return specs


def _piling_cluster(placer: _Placer, rng: np.random.Generator, center: np.ndarray,
                    axis: float, half_len: float, half_wid: float) -> None:
    """3-7 pilings inside the orbit's inner ellipse (the dolphin of a pier)."""
    for _ in range(int(rng.integers(3, 8))):
        for _attempt in range(10):
            local = rng.uniform(-1, 1, 2) * (half_len, half_wid) * 0.8
            if placer.add(_piling_spec(rng, center + _rotate(local, axis))):
                break


def _rock_pile(placer: _Placer, rng: np.random.Generator, center: np.ndarray, axis: float,
               half_len: float, half_wid: float) -> None:
    """A big rock and 3-8 smaller ones inside the orbit's inner ellipse."""
    big = (0.8 * min(half_len, 1.6), 0.8 * min(half_wid, 1.5), rng.uniform(0.7, 1.3))
    placer.add(_rock(rng, center, big), must=True)
    for _ in range(int(rng.integers(3, 9))):
        local = rng.uniform(-1, 1, 2) * (half_len, half_wid)
        radii = (rng.uniform(0.3, 0.8), rng.uniform(0.3, 0.8), rng.uniform(0.25, 0.7))
        placer.add(_rock(rng, center + _rotate(local, axis), radii))


def _rock(rng: np.random.Generator, xy: np.ndarray,
          radii: tuple[float, float, float]) -> StructureSpec:
    extra = {"tilt": float(rng.uniform(0, 0.4)), "sink": float(rng.uniform(0.2, 0.5)),
             "lumpiness": float(rng.uniform(0.2, 0.45))}
    return StructureSpec(0, "rock", (float(xy[0]), float(xy[1])),
                         float(rng.uniform(-np.pi, np.pi)), tuple(float(r) for r in radii), extra)


def _wall(rng: np.random.Generator, center: np.ndarray, axis: float) -> StructureSpec:
    """A quay wall along ``axis``: 14-30 m long, 1.2 m thick, 4-6 m above the seabed."""
    return StructureSpec(0, "quay_wall", (float(center[0]), float(center[1])), float(axis),
                         (float(rng.uniform(14.0, 30.0)), 1.2, float(rng.uniform(4.0, 6.0))))


def _hull(rng: np.random.Generator, center: np.ndarray, axis: float, length: float,
          beam: float) -> StructureSpec:
    """A wreck lying on the seabed, heeled and partly buried, with a deckhouse."""
    extra = {"heel": float(rng.choice([-1, 1]) * rng.uniform(0.12, 0.5)),
             "burial": float(rng.uniform(0.25, 0.45)),
             "house_length": float(rng.uniform(1.8, 3.0)),
             "house_height": float(rng.uniform(0.9, 1.4)),
             "house_at": float(rng.uniform(-0.3, 0.05))}
    return StructureSpec(0, "hull", (float(center[0]), float(center[1])), float(axis),
                         (float(length), float(beam), float(rng.uniform(1.6, 2.4))), extra)


def _place_clutter(placer: _Placer, plan: PathPlan, rng: np.random.Generator,
                   seconds: float) -> None:
    """Rocks and mounds along the path (ahead of it too), sometimes a lone piling."""
    inside = plan.in_scene(seconds)
    path, yaw = plan.xy[inside], plan.yaw[inside]
    ahead = path[-1] + 8.0 * np.array([np.cos(yaw[-1]), np.sin(yaw[-1])])
    anchors = np.concatenate([path, ahead[None]])
    for _ in range(int(rng.integers(3, 7))):
        xy = _near(rng, anchors, 2.0, 9.0)
        placer.add(StructureSpec(0, "mound", (float(xy[0]), float(xy[1])), 0.0,
                                 (float(rng.uniform(0.3, 0.9)), float(rng.uniform(0.8, 2.2)))))
    for _ in range(int(rng.integers(8, 18))):
        radii = (rng.uniform(0.25, 1.0), rng.uniform(0.25, 0.9), rng.uniform(0.2, 0.75))
        placer.add(_rock(rng, _near(rng, anchors, 0.0, 9.0), radii))
    for _ in range(int(rng.integers(0, 3))):
        placer.add(_piling_spec(rng, _near(rng, anchors, 2.0, 8.0)))


def _near(rng: np.random.Generator, anchors: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """A point lo-hi metres from a random anchor point, in a random direction."""
    anchor = anchors[rng.integers(0, anchors.shape[0])]
    angle, dist = rng.uniform(-np.pi, np.pi), rng.uniform(lo, hi)
    return anchor + dist * np.array([np.cos(angle), np.sin(angle)])


def _unit(angle: float) -> np.ndarray:
    return np.array([np.cos(angle), np.sin(angle)])


def _rotate(v: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])
