"""Test data lives in ``tests/data``; the real recording (MIT, licence beside it) in ``tests/data/real``.

No test reads anything outside the repository: a fresh clone carries everything its tests need.
"""
