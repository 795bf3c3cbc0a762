"""Shared test fixtures. Shared data lives in ``../shared`` relative to the repo root."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = REPO_ROOT.parent / "shared"
SONAR_RECORDING = SHARED_DIR / "data" / "ship_short.sonar"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED_DIR.is_dir():
        pytest.fail(f"shared data not found at {SHARED_DIR} (expected ../shared beside the repo)")
    return SHARED_DIR


@pytest.fixture(scope="session")
def sonar_recording(shared_dir: Path) -> Path:
    if not SONAR_RECORDING.is_file():
        pytest.fail(f"real sonar recording missing: {SONAR_RECORDING}")
    return SONAR_RECORDING
