"""Session numbers and their directory names (USCenes sessions are numbered 2..8)."""

from __future__ import annotations

from pathlib import Path

from .errors import ConfigError

ALL_SESSIONS: tuple[int, ...] = (2, 3, 4, 5, 6, 7, 8)
DEFAULT_SPLIT: dict[str, tuple[int, ...]] = {"train": (2, 3, 6, 7, 8), "val": (5,), "test": (4,)}

DEFAULT_RAW_ROOT = Path("data/raw")
DEFAULT_TARGETS_ROOT = Path("data/targets")


def parse_sessions(spec: str, valid: tuple[int, ...] = ALL_SESSIONS) -> tuple[int, ...]:
    """``"4"``, ``"2,3,5-8"`` or ``"all"`` -> sorted unique session numbers.

    Raises ``ConfigError`` naming the offending part and the valid sessions.
    """
    spec = spec.strip().lower()
    if spec == "all":
        return valid
    found: set[int] = set()
    for part in filter(None, (p.strip() for p in spec.split(","))):
        lo, sep, hi = part.partition("-")
        try:
            first, last = (int(lo), int(hi)) if sep else (int(part), int(part))
        except ValueError:
            raise ConfigError(f"session {part!r}: expected a number, a range like 5-8, or 'all'") from None
        if first > last:
            raise ConfigError(f"session range {part!r} is empty")
        for s in range(first, last + 1):
            if s not in valid:
                raise ConfigError(
                    f"unknown session {s}; sessions are {', '.join(map(str, valid))} (or 'all')"
                )
            found.add(s)
    if not found:
        raise ConfigError(f"no session in {spec!r}")
    return tuple(sorted(found))


def session_dirname(session: int) -> str:
    """4 -> ``session_04``."""
    return f"session_{session:02d}"
