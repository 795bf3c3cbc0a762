"""Machine-readable schemas (``*.schema.json``), shipped as package data ``uscenes_tools.schemas``.

Read with ``importlib.resources`` (``uscenes_tools.store.load_schema``); see README.md here.
"""
