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
# for the inia19 float32 macaque T1 that the lossy-mode tests read; chromium, the headless
# browser (software WebGL) in which the interop test runs Neuroglancer on the OME-Zarr view
APT_PACKAGES="build-essential libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libopenvdb-tools
    libx11-6 libxrender1 libxfixes3 libxi6 libxkbcommon0 libxext6 libsm6 libgl1 mricron-data chromium"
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
    # HAARVOL_FUZZ_SECONDS: the random fuzz of tests/reliability/test_fuzz_random.py, per interpreter
    HAARVOL_STRICT_SKIPS=1 HAARVOL_FUZZ_SECONDS="${HAARVOL_FUZZ_SECONDS:-60}" "$venv/bin/python" -m pytest "$@"
}

run_suite python3 "numpy>=1.26,<2" .venv-test-py311 lint "$@"

# The Blender LTS releases: the add-on's bpy tests again, a subset, on bpy 4.2 and 4.5
# (Python 3.11, numpy 1.26). The extension's wheels (haarvol and what it bundles) are built
# once with the 3.11 venv; each LTS venv is that release's bpy, numpy, pytest, the bundled
# wheels but haarvol's, and haarvol as the 3.11 venv's editable install of this checkout (the
# same interpreter, its C kernels built in place in core/: no second compile; and, as an
# editable install, it never shadows the haarvol wheel inside the installed extension). Each
# release's own extension builder zips the wheels and the zip is installed
# (HAARVOL_EXTENSION_WHEELS, tests/blender/test_extension.py).
# The bpy 4.2 wheel has no openvdb module: there the volume target's tests are left out and
# tests/blender/test_lts.py checks its one-line message instead.
LTS_COMMON="tests/blender/test_addon.py::test_register_and_unregister_twice
    tests/blender/test_addon.py::test_each_refinement_updates_the_plane_images
    tests/blender/test_lts.py tests/blender/test_extension.py"
LTS_45="$LTS_COMMON tests/blender/test_addon.py::test_load_preview_builds_the_objects
    tests/blender/test_addon.py::test_each_refinement_halves_the_voxels_and_loads_the_store_level
    tests/blender/test_ui_slices.py"
LTS_42="$LTS_COMMON tests/blender/test_addon.py::test_load_preview_builds_the_objects[PLANES]
    tests/blender/test_ui_slices.py::test_plane_levels_are_staged_page_by_page_and_swapped_in_one_call
    tests/blender/test_ui_slices.py::test_a_cancel_while_staging_leaves_the_previous_level_whole_and_nothing_staged[PLANES]"
lts_venv() {
    local version=$1 venv=$2 wheels=$3
    rm -rf "$venv"
    python3 -m venv "$venv"
    "$venv/bin/python" -m pip install -q "bpy==$version.*" "numpy>=1.26,<2" "pytest>=8" \
        $(find "$wheels" -name '*.whl' ! -name 'haarvol-*')
    cp -r .venv-test-py311/lib/python3.11/site-packages/__editable__*haarvol* \
        .venv-test-py311/lib/python3.11/site-packages/haarvol-*.dist-info "$venv/lib/python3.11/site-packages/"
}
lts_tests() {
    local version=$1 venv=$2 wheels=$3 tests=$4
    echo "== bpy $version LTS in $venv: $("$venv/bin/python" -c 'import importlib.metadata as m; print(m.version("bpy"))')"
    # shellcheck disable=SC2086 # $tests is a list of test ids
    HAARVOL_STRICT_SKIPS=1 HAARVOL_EXTENSION_WHEELS="$wheels" "$venv/bin/python" -m pytest -q $tests
}
run_lts_releases() {
    local lts lts_began venv42 venv45
    lts=$(mktemp -d)
    lts_began=$SECONDS
    .venv-test-py311/bin/python blender_addon/build.py --wheel-dir "$lts/wheels" --output-dir "$lts/dist" >"$lts/build.log" 2>&1 ||
        { cat "$lts/build.log"; exit 1; }
    # both venvs at once: the installs overlap (measured here: 150 s together, 170 s one after the other)
    lts_venv 4.2 .venv-bpy42 "$lts/wheels" >"$lts/venv-4.2.log" 2>&1 &
    venv42=$!
    lts_venv 4.5 .venv-bpy45 "$lts/wheels" >"$lts/venv-4.5.log" 2>&1 &
    venv45=$!
    wait "$venv42" || { cat "$lts/venv-4.2.log"; exit 1; }
    wait "$venv45" || { cat "$lts/venv-4.5.log"; exit 1; }
    echo "== the LTS venvs are ready after $((SECONDS - lts_began)) s"
    lts_tests 4.2 .venv-bpy42 "$lts/wheels" "$LTS_42"
    lts_tests 4.5 .venv-bpy45 "$lts/wheels" "$LTS_45"
    rm -rf "$lts"
    echo "== the LTS releases took $((SECONDS - lts_began)) s"
}
# HAARVOL_LTS=0 leaves this step out (a quick local run)
if [ "${HAARVOL_LTS:-1}" != 0 ]; then
    run_lts_releases
fi
if python313=$(find_python313); then
    run_suite "$python313" "numpy>=2.2" .venv-test-py313 no-lint "$@"
else
    echo "== no Python 3.13 on this machine: the numpy 2 run is left out"
fi
