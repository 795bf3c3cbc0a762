"""What an experiment config's values must satisfy beyond their types, as one table of named
checks; every problem of a config is reported at once.

Types are checked where a table is parsed (``uscenes_tools.config.parse_section``, called by
``aquabev.config``); ranges and invariants are here and only here. A check names the fields it
reads and applies to every section that has all of them, so the baselines' tables, which share
groups of fields (``aquabev.hparams.Volume``, ...), share their checks too. Its message names the
dotted keys and their values: ``model.voxformer.z_min_m = 3.0: must be < z_max_m
(model.voxformer.z_max_m = -3.0)``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from uscenes_tools.errors import ConfigError

INPUT_NORMS = ("dataset", "per_image", "retinex", "luminance")  # aquabev.model.encoder says what each does
SELECTIONS = ("best", "smoothed")  # aquabev.train.select_epoch


@dataclass(frozen=True)
class Check:
    """``holds(*values of fields)`` must be true; ``must`` says what, about the first field."""

    name: str
    fields: tuple[str, ...]
    holds: Callable[..., bool]
    must: str


def at_least_one(*fields: str) -> list[Check]:
    return [Check(f"{f} >= 1", (f,), lambda v: v >= 1, "must be >= 1") for f in fields]


def less(low: str, high: str, *, positive: bool = False) -> Check:
    if positive:
        return Check(f"0 < {low} < {high}", (low, high), lambda a, b: 0 < a < b, f"must be in (0, {high})")
    return Check(f"{low} < {high}", (low, high), lambda a, b: a < b, f"must be < {high}")


def probability(field: str) -> Check:
    return Check(f"{field} in [0, 1]", (field,), lambda v: 0.0 <= v <= 1.0, "must be in [0, 1]")


CHECKS: tuple[Check, ...] = (
    # [model]
    Check("heads divide the width", ("embed_dim", "num_heads"), lambda c, h: h >= 1 and c % h == 0,
          "must be divisible by num_heads"),
    Check("a feature level", ("feature_levels",), lambda levels: len(levels) > 0, "must name at least one level"),
    Check("a known input normalisation", ("input_norm",), lambda v: v in INPUT_NORMS,
          f"must be one of {', '.join(INPUT_NORMS)}"),
    # [model.aquabev]
    *at_least_one("num_azimuth", "num_range", "decoder_kernel", "cartesian_stride"),
    Check("prior_gate_gain > 0", ("prior_gate_gain",), lambda v: v > 0, "must be > 0"),
    Check("prior_gate_visibility_bands >= 0", ("prior_gate_visibility_bands",), lambda v: v >= 0, "must be >= 0"),
    # [model.prior]
    Check("threshold in (0, 1)", ("threshold",), lambda v: 0.0 < v < 1.0, "must be in (0, 1)"),
    # the baselines' tables
    *at_least_one("bev_stride", "height_bins", "num_points", "num_scales", "depth_bins", "num_proposals", "window",
                  "num_gaussians", "splat_radius"),
    less("z_min_m", "z_max_m"),
    less("depth_min_m", "depth_max_m", positive=True),
    # [data]
    *at_least_one("image_height", "image_width", "block_size"),
    probability("flip_prob"),
    probability("mixup_prob"),
    Check("mixup_alpha > 0", ("mixup_alpha",), lambda v: v > 0, "must be > 0"),
    Check("water in [0, 1]", ("water",), lambda v: 0.0 <= v <= 1.0, "must be in [0, 1]"),
    # [train]
    *at_least_one("epochs", "batch_size", "eval_batch_size"),
    Check("lr > 0", ("lr",), lambda v: v > 0, "must be > 0"),
    Check("weight_decay >= 0", ("weight_decay",), lambda v: v >= 0, "must be >= 0"),
    Check("warmup_fraction in [0, 1)", ("warmup_fraction",), lambda v: 0 <= v < 1, "must be in [0, 1)"),
    Check("a known selection rule", ("selection",), lambda v: v in SELECTIONS, f"must be one of {', '.join(SELECTIONS)}"),
    *at_least_one("selection_window"),
)


def section_problems(section: Any, where: str) -> list[str]:
    """The failed checks of one dataclass ``section`` found at dotted key ``where``."""
    names = {f.name for f in dataclasses.fields(section)}
    problems = []
    for check in CHECKS:
        if not names.issuperset(check.fields):
            continue
        values = [getattr(section, f) for f in check.fields]
        if not check.holds(*values):
            first, *others = zip(check.fields, values, strict=True)
            context = ", ".join(f"{where}.{f} = {v!r}" for f, v in others)
            problems.append(f"{where}.{first[0]} = {first[1]!r}: {check.must}" + (f" ({context})" if context else ""))
    return problems


def raise_problems(sections: Iterable[tuple[str, Any]]) -> None:
    """``ConfigError`` listing every failed check of the ``(where, section)`` pairs, if any."""
    problems = [p for where, section in sections for p in section_problems(section, where)]
    if problems:
        raise ConfigError(problems[0] if len(problems) == 1 else f"{len(problems)} problems: " + "; ".join(problems))
