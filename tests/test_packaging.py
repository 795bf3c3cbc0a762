"""What the wheel holds and what it needs: declared dependencies match the imports (read with
ast), every package and its data are in ``pyproject.toml``, and the bundled files are found
through ``importlib.resources``. The installed-wheel run itself is ``.ci/wheel_smoke.sh``."""

from __future__ import annotations

import ast
import functools
import importlib.metadata
import re
import sys
import tomllib
from importlib import resources
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
FIRST_PARTY_PACKAGES = {"uscenes_tools", "aquabev"}
FIRST_PARTY = {*FIRST_PARTY_PACKAGES, "pipelines", "schemas", "tests"} | {
    p.stem for d in ("tests", "benchmarks") for p in (ROOT / d).rglob("*.py")} | {  # test_build, ...
    p.parent.name for p in (ROOT / "tests").rglob("__init__.py")}  # the test packages (qa, rosio, sim)
NEWER_STDLIB = {"compression"}  # stdlib from Python 3.14 (imported behind a version check)


def _dist_name(requirement: str) -> str:
    """``"ruamel.yaml>=0.17"`` -> ``"ruamel-yaml"`` (PEP 503 normalised)."""
    match = re.match(r"[A-Za-z0-9][A-Za-z0-9._-]*", requirement)
    assert match, requirement
    return re.sub(r"[-_.]+", "-", match.group(0)).lower()


DEPENDENCIES = {_dist_name(r) for r in PYPROJECT["project"]["dependencies"]}
EXTRAS = {name: {_dist_name(r) for r in reqs}
          for name, reqs in PYPROJECT["project"]["optional-dependencies"].items()}


def _imports(*roots: str) -> dict[str, set[str]]:
    """Top-level names of every absolute import under ``roots`` -> the files importing them."""
    found: dict[str, set[str]] = {}
    for root in roots:
        for path in sorted((ROOT / root).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    names = [alias.name for alias in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                else:
                    continue
                for name in names:
                    top = name.partition(".")[0]
                    if top not in sys.stdlib_module_names and top not in FIRST_PARTY | NEWER_STDLIB:
                        found.setdefault(top, set()).add(str(path.relative_to(ROOT)))
    return found


@functools.cache
def _packages_distributions() -> dict[str, list[str]]:
    return importlib.metadata.packages_distributions()  # scans every installed distribution


def _distributions(import_name: str) -> set[str]:
    return {_dist_name(d) for d in _packages_distributions().get(import_name, [])}


def _undeclared(imports: dict[str, set[str]], declared: set[str]) -> list[str]:
    return [f"{name} (imported by {', '.join(sorted(files))}; installed by "
            f"{', '.join(sorted(_distributions(name))) or 'nothing'})"
            for name, files in sorted(imports.items()) if not _distributions(name) & declared]


CLUSTER_MODULE = "uscenes_tools/build/cluster.py"  # the Dask executor: the cluster extra's only user


def test_every_import_of_the_toolkit_is_a_declared_dependency() -> None:
    """uscenes_tools runs on the base install: each third-party import is in [project]
    dependencies itself, not only as another package's dependency. The Dask executor's
    module may import the cluster extra too (console imports that module lazily)."""
    imports = _imports("uscenes_tools")
    base = {name: files - {CLUSTER_MODULE} for name, files in imports.items()}
    assert _undeclared({name: files for name, files in base.items() if files}, DEPENDENCIES) == []
    cluster = {name: {CLUSTER_MODULE} for name, files in imports.items() if CLUSTER_MODULE in files}
    assert _undeclared(cluster, DEPENDENCIES | EXTRAS["cluster"]) == []


def test_every_import_of_the_model_is_declared_in_the_base_or_the_model_extra() -> None:
    """The deploy extra too: ONNX export and the onnxruntime predictor import onnx, onnxruntime."""
    assert _undeclared(_imports("aquabev"), DEPENDENCIES | EXTRAS["model"] | EXTRAS["deploy"]) == []


def test_every_import_of_the_tests_and_benchmarks_is_declared() -> None:
    declared = DEPENDENCIES | EXTRAS["model"] | EXTRAS["dev"] | EXTRAS["deploy"] | EXTRAS["cluster"]
    assert _undeclared(_imports("tests", "benchmarks", "docs"), declared) == []


def test_every_declared_dependency_is_imported() -> None:
    """Nothing in [project] dependencies that the code does not import."""
    imported = set().union(*(_distributions(n) for n in _imports("uscenes_tools", "aquabev")))
    imported |= {"backports-zstd"} if sys.version_info >= (3, 14) else set()
    assert sorted(DEPENDENCIES - imported) == []


def test_every_dev_package_is_used() -> None:
    """dev: what the tests and benchmarks import, plus the tools CI runs (ruff)."""
    imported = set().union(*(_distributions(n) for n in _imports("tests", "benchmarks")))
    assert sorted(EXTRAS["dev"] - imported - DEPENDENCIES - {"ruff"}) == []


def test_the_package_list_names_every_package_of_the_tree() -> None:
    setuptools = PYPROJECT["tool"]["setuptools"]
    mapped = setuptools["package-dir"]
    found = {".".join(p.parent.relative_to(ROOT).parts)
             for root in ("uscenes_tools", "aquabev") for p in (ROOT / root).rglob("__init__.py")}
    found |= set(mapped)
    assert sorted(setuptools["packages"]) == sorted(found)
    for package, directory in mapped.items():
        assert (ROOT / directory / "__init__.py").is_file(), (package, directory)


@pytest.mark.parametrize(("package", "sub", "repository_dir", "pattern"), [
    ("uscenes_tools.pipelines", "", "pipelines", "*.toml"),
    ("uscenes_tools.schemas", "", "schemas", "*.schema.json"),
    ("aquabev", "configs", "aquabev/configs", "*.toml"),
])
def test_bundled_files_are_package_data_found_by_importlib_resources(
        package: str, sub: str, repository_dir: str, pattern: str) -> None:
    """The files a wheel ships are the repository's, declared as package data, and the
    installed package (editable here, a wheel in .ci/wheel_smoke.sh) finds them by name."""
    in_repository = sorted(p.name for p in (ROOT / repository_dir).glob(pattern))
    assert in_repository
    declared = PYPROJECT["tool"]["setuptools"]["package-data"][package]
    assert f"{sub}/{pattern}".lstrip("/") in declared
    root = resources.files(package)
    root = root / sub if sub else root
    assert sorted(p.name for p in root.iterdir() if p.match(pattern)) == in_repository


def test_no_code_finds_package_data_relative_to_the_source_tree() -> None:
    """``Path(__file__).parent.parent / "pipelines"`` works from a checkout only."""
    offenders = []
    for root in ("uscenes_tools", "aquabev"):
        for path in sorted((ROOT / root).rglob("*.py")):
            for number, line in enumerate(path.read_text().splitlines(), 1):
                if "__file__" in line and re.search(r"pipelines|schemas|configs", line):
                    offenders.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()}")
    assert offenders == []


def test_no_test_folder_shadows_a_package() -> None:
    """A folder ``tests/aquabev/`` (no ``__init__.py``) on pytest's sys.path is a namespace
    portion named ``aquabev``: under plain ``pytest`` it wins over the editable install's
    finder, and ``importlib.resources`` then looks for the bundled configs in the tests."""
    shadows = sorted(p.name for p in (ROOT / "tests").rglob("*") if p.is_dir() and p.name in FIRST_PARTY_PACKAGES)
    assert shadows == []
