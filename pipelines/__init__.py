"""Bundled pipeline definitions (``*.toml``), shipped as package data ``uscenes_tools.pipelines``.

Read with ``importlib.resources`` (``uscenes_tools.config``); a definition of your own is given
by path instead (``--pipeline my_rig.toml``).
"""
