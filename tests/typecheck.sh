#!/usr/bin/env bash
# mypy over haarvol (core/ + io/, strict) and the Blender add-on (not strict), through a
# link tree that gives the folders their package names. Arguments go to mypy.
set -euo pipefail
cd "$(dirname "$0")/.."
python=${PYTHON:-python}
# absolute, without resolving the venv's symlink: the mypy run below changes folder
case $python in */*) python="$(cd "$(dirname "$python")" && pwd)/$(basename "$python")" ;; esac
rm -rf .typecheck && mkdir -p .typecheck/haarvol
for entry in core/*; do
    ln -s "../../$entry" ".typecheck/haarvol/$(basename "$entry")"
done
ln -s ../../io .typecheck/haarvol/io
# from inside the link tree: at the repository root the folder io/ would shadow the standard io
(cd .typecheck && "$python" -m mypy --config-file ../pyproject.toml -p haarvol "$@")
# the add-on: the default (non-strict) checks, bpy and mathutils untyped, haarvol as it is
MYPYPATH=.typecheck "$python" -m mypy --config-file "" --cache-dir .typecheck/.mypy_cache --python-version 3.11 --ignore-missing-imports \
    --follow-imports=silent blender_addon "$@"
