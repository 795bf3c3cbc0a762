#!/usr/bin/env bash
# The wheel as a user installs it: built from the checkout's files, installed into a venv
# outside the checkout, run with `python -I` from a folder outside it, so that anything that
# works only from a checkout (files found relative to the source tree, an undeclared package
# module) fails here. The dependencies are not installed again: the venv reads the checkout's
# .venv site-packages through a .pth file (a .pth line adds a directory to sys.path without
# running that directory's own .pth files, so .venv's editable install stays out); the project
# itself comes only from the wheel (--no-deps).
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
python="${PYTHON:-$repo/.venv/bin/python}"
start=$SECONDS
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

# Build from a copy of the files git would ship (tracked + untracked, not ignored), so a stale
# build/ or an ignored file of this checkout cannot slip into the wheel.
mkdir "$work/src"
git -C "$repo" ls-files -z --cached --others --exclude-standard \
  | (cd "$repo" && xargs -0 tar -cf - --ignore-failed-read 2>/dev/null) | tar -xf - -C "$work/src"
"$python" -m pip wheel -q --no-deps "$work/src" -w "$work/dist"
wheel="$(ls "$work"/dist/uscenes_tools-*.whl)"
contents="$("$python" -c 'import sys, zipfile; print(*zipfile.ZipFile(sys.argv[1]).namelist(), sep="\n")' "$wheel")"
for file in uscenes_tools/pipelines/uscenes.toml uscenes_tools/pipelines/wlsonar_native.toml \
            uscenes_tools/schemas/targets.schema.json uscenes_tools/schemas/frames.schema.json \
            uscenes_tools/schemas/pipeline.schema.json aquabev/configs/paper.toml; do
  grep -qx "$file" <<<"$contents" || { echo "wheel smoke: $file missing from $(basename "$wheel")"; exit 1; }
done

"$python" -m venv --without-pip "$work/venv"
venv_python="$work/venv/bin/python"
deps="$("$python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
site="$("$venv_python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
echo "$deps" > "$site/_checkout_venv_deps.pth"
"$venv_python" -m pip install -q --no-deps --force-reinstall "$wheel"

mkdir "$work/run" && cd "$work/run"
py() { "$venv_python" -I "$@"; }
cli() { "$venv_python" -I "$work/venv/bin/uscenes-tools" "$@"; }

# The project is imported from the wheel, and nothing of the checkout is on the path.
py - "$repo" "$site" <<'PY'
import sys
from importlib import resources

import aquabev
import uscenes_tools

repo, site = sys.argv[1:3]
for module in (uscenes_tools, aquabev):
    assert module.__file__.startswith(site), f"{module.__name__} imported from {module.__file__}"
for package in ("uscenes_tools.pipelines", "uscenes_tools.schemas"):
    assert str(resources.files(package)).startswith(site), resources.files(package)
assert not [p for p in sys.path if p.startswith(repo + "/") and not p.startswith(repo + "/.venv/")], sys.path
PY

cli synth --out raw --sessions 4 --scenes-per-session 1 --seconds 2 --seed 0
cli build-targets --session 4 --raw-root raw --out targets --workers 1
cli validate targets/session_04

# Every bundled model config loads (the same set as the repository's aquabev/configs/).
expected="$(cd "$repo/aquabev/configs" && ls *.toml | sed 's/\.toml$//' | sort | tr '\n' ' ')"
py - "$expected" <<'PY'
import sys

from aquabev.config import bundled_configs, load_config

expected = sys.argv[1].split()
assert bundled_configs() == expected, (bundled_configs(), expected)
for name in expected:
    load_config(name)
print(f"loaded {len(expected)} bundled model configs: {', '.join(expected)}")
PY

echo "wheel smoke: $(basename "$wheel") installed outside the checkout, synth -> build-targets -> validate and the model configs passed in $((SECONDS - start)) s"
