"""Test data lives in ``tests/data``; the real recording (MIT, licence beside it) in ``tests/data/real``.

No test reads ``../shared``: a fresh clone carries everything its tests need.
"""
