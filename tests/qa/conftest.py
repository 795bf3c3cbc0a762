"""Shared fixtures of the QA tests."""

from __future__ import annotations

import pytest

from uscenes_tools.qa.browser import find_chromium


@pytest.fixture(scope="session")
def chromium() -> str:
    """Path of headless Chromium; the browser tests are skipped, saying why, without one."""
    path = find_chromium()
    if path is None:
        pytest.skip("no chromium on PATH (CI installs Debian's `chromium`; apt-get install chromium)")
    return path
