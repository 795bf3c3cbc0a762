"""Shared test helpers: scenes, stores and cameras that several test modules build."""
