"""Names the log has that are like the one asked for: the suggestions of every diagnosis.

The reader, ``inspect --pipeline`` and the build's diagnoses phrase "what to set" the same way.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Sequence

_LISTED = 8  # names listed in a line before "..."


def nearest_names(name: str, candidates: Iterable[str], n: int = 3) -> list[str]:
    """The ``n`` names of ``candidates`` most like ``name`` (tf2 frame ids compare unslashed)."""
    pool = sorted(set(candidates))
    close = difflib.get_close_matches(name, pool, n=n, cutoff=0.55)
    # "sonar" vs "sonar_link": a prefix or part match is as telling as a close spelling
    parts = [c for c in pool if c not in close and (name in c or c in name) and c]
    return (close + parts)[:n]


def listed(names: Sequence[str], what: str) -> str:
    """``frames in the log: a, b, c, ...`` (at most ``_LISTED`` names)."""
    shown = ", ".join(names[:_LISTED]) + (", ..." if len(names) > _LISTED else "")
    return f"{what}: {shown or 'none'}"


def set_key(key: str, suggestions: Sequence[str]) -> str:
    """``set frames.sonar (nearest in the log: sonar_link)``."""
    if not suggestions:
        return f"set {key}"
    return f"set {key} (nearest in the log: {', '.join(suggestions)})"


def topic_suggestions(topic: str, msgtype: str, topic_types: dict[str, str]) -> list[str]:
    """Topics of the expected type (the likely fix), else the names closest to ``topic``."""
    typed = [t for t, m in sorted(topic_types.items()) if m == msgtype and t != topic]
    close = [t for t in nearest_names(topic, topic_types) if t != topic]
    return [f"{t} ({topic_types[t]})" for t in (typed or close)[:3]]
