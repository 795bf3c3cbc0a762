"""The public API: every exported name resolves, ``import`` stays light, docs/api.md runs."""

from __future__ import annotations

import contextlib
import doctest
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

import aquabev
import uscenes_tools

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "zarr", "numba", "open3d", "dask")


@pytest.mark.parametrize("package", [uscenes_tools, aquabev], ids=lambda p: p.__name__)
def test_every_exported_name_resolves(package) -> None:
    assert package.__all__ == sorted(package._EXPORTS)
    for name in package.__all__:
        value = getattr(package, name)
        assert callable(value) and not isinstance(value, type(package)), name  # never a module
    with contextlib.suppress(ImportError):  # importing a submodule must not change an export
        importlib.import_module(f"{package.__name__}.train")
        importlib.import_module(f"{package.__name__}.evaluate")
    assert all(callable(getattr(package, name)) for name in package.__all__)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        package.nope  # noqa: B018 - the attribute access is the test


def test_importing_the_packages_loads_no_heavy_dependency() -> None:
    code = ("import sys, uscenes_tools, aquabev\n"
            f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))\n"
            "from uscenes_tools import TargetsReader, open_log, build_session\n"
            "print('zarr' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=REPO).stdout.splitlines()
    assert out == ["[]", "True"]  # nothing at import; the reader's zarr once it is asked for


@pytest.mark.model
def test_docs_api_examples_run(monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("torch")
    monkeypatch.chdir(REPO)  # the examples name files of tests/data from the repository root
    result = doctest.testfile(str(REPO / "docs" / "api.md"), module_relative=False)
    assert result.attempted >= 20 and result.failed == 0, result
