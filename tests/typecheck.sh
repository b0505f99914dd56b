#!/usr/bin/env bash
# mypy over haarvol (core/ + io/, strict) and the Blender add-on (not strict), through a
# link tree that gives the folders their package names. Arguments go to mypy.
set -euo pipefail
cd "$(dirname "$0")/.."
python=${PYTHON:-python}
rm -rf .typecheck && mkdir -p .typecheck/haarvol
for entry in core/*; do
    ln -s "../../$entry" ".typecheck/haarvol/$(basename "$entry")"
done
ln -s ../../io .typecheck/haarvol/io
"$python" -m mypy -p haarvol "$@"
# the add-on: the default (non-strict) checks, bpy and mathutils untyped, haarvol as it is
MYPYPATH=.typecheck "$python" -m mypy --config-file /dev/null --python-version 3.11 --ignore-missing-imports \
    --follow-imports=silent blender_addon "$@"
