#!/usr/bin/env bash
# The whole test suite on a fresh Debian machine (root): installs what it needs, then
# runs pytest on Python 3.11 with numpy 1.26 (as inside Blender 5.0 and the LTS
# releases) and, where a Python 3.13 exists, again on 3.13 with numpy 2 (Blender 5.1+).
# Before the first interpreter's tests: ruff and mypy (tests/typecheck.sh, against numpy
# 1.26's stubs); either failing fails the run. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."

# a C compiler for the fused kernel; EGL on Mesa llvmpipe for the headless renderers
# (moderngl, pyvista); vdb_print, an independent OpenVDB reader the export tests use
# and the X/GL libraries the bpy module links against (it opens no display); mricron-data
# for the inia19 float32 macaque T1 that the lossy-mode tests read
APT_PACKAGES="build-essential libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libopenvdb-tools
    libx11-6 libxrender1 libxfixes3 libxi6 libxkbcommon0 libxext6 libsm6 libgl1 mricron-data"
missing=$(for p in $APT_PACKAGES; do dpkg -s "$p" >/dev/null 2>&1 || echo "$p"; done)
if [ -n "$missing" ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $missing
fi

find_python313() {
    local candidate
    for candidate in "$(command -v python3.13 || true)" /root/.pyenv/versions/3.13*/bin/python3.13 \
        /usr/local/bin/python3.13 /usr/bin/python3.13; do
        if [ -n "$candidate" ] && [ -x "$candidate" ] &&
            "$candidate" -c 'import sys; assert sys.version_info[:2] == (3, 13)' 2>/dev/null; then
            echo "$candidate"
            return 0
        fi
    done
    return 1
}

run_suite() {
    local python=$1 numpy_spec=$2 venv=$3 lint=$4
    shift 4
    echo "== $("$python" --version) with $numpy_spec in $venv"
    "$python" -m venv "$venv"
    "$venv/bin/python" -m pip install -q --upgrade pip
    "$venv/bin/python" -m pip install -q -e ".[all]" "$numpy_spec"
    if [ "$lint" = lint ]; then
        echo "== lint (ruff) and types (mypy: strict on haarvol and haarvol.io)"
        "$venv/bin/python" -m ruff check core io blender_addon tests samples
        PYTHON="$venv/bin/python" ./tests/typecheck.sh
    fi
    HAARVOL_STRICT_SKIPS=1 "$venv/bin/python" -m pytest "$@"
}

run_suite python3 "numpy>=1.26,<2" .venv-test-py311 lint "$@"
if python313=$(find_python313); then
    run_suite "$python313" "numpy>=2.2" .venv-test-py313 no-lint "$@"
else
    echo "== no Python 3.13 on this machine: the numpy 2 run is left out"
fi
