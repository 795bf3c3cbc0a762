"""Files shipped with the packages: bundled pipeline definitions, schemas and model configs.

``pipelines/`` and ``schemas/`` stay at the top of the repository, where users look for them;
``pyproject.toml`` ships them as the data packages ``uscenes_tools.pipelines`` and
``uscenes_tools.schemas`` (an editable install maps the same names onto the checkout), and
``aquabev/configs/`` as package data of ``aquabev``. They are found through
``importlib.resources`` only, never relative to the source tree, so an installed wheel finds
its own files wherever it was installed.
"""

from __future__ import annotations

import json
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

from .errors import FormatError, UScenesError

SCHEMAS_PACKAGE = "uscenes_tools.schemas"  # schemas/ of the repository, as package data


def data_dir(package: str, sub: str = "") -> Path:
    """The directory of package data ``package`` (``sub`` inside it), e.g. ``uscenes_tools.schemas``.

    Every install of this project (a wheel, ``pip install -e .``) unpacks it on the file system,
    so the resource is a real directory and is returned as a ``Path``: messages can name it and a
    bundled file is used like a user's own.
    """
    try:
        root = resources.files(package)
    except ModuleNotFoundError:
        raise UScenesError(
            f"bundled data {package!r} is not installed: install the project "
            "(`pip install -e .` in a checkout, or its wheel)") from None
    if not isinstance(root, Path):
        raise UScenesError(f"bundled data {package!r} is not a directory on disk ({root!r}); "
                           "install the project unzipped (pip does)")
    return root / sub if sub else root


@cache
def load_schema(name: str) -> dict[str, Any]:
    """A JSON file of ``schemas/`` (``targets``, ``frames`` or ``pipeline``), parsed."""
    path = data_dir(SCHEMAS_PACKAGE) / f"{name}.schema.json"
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise FormatError(f"schema {path} cannot be read: {exc}") from exc
