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

make_venv() {
    local python=$1 numpy_spec=$2 venv=$3
    "$python" -m venv "$venv"
    "$venv/bin/python" -m pip install -q --upgrade pip
    "$venv/bin/python" -m pip install -q -e ".[all]" "$numpy_spec"
}
# haarvol[all]'s requirements, the self-references expanded: what a venv needs besides haarvol
all_requirements() {
    python3 - <<'PY'
import re, tomllib
extras = tomllib.load(open("pyproject.toml", "rb"))["project"]["optional-dependencies"]
def expand(name):
    for req in extras[name]:
        own = re.fullmatch(r"haarvol\[(.*)\]", req)
        yield from (r for part in own.group(1).split(",") for r in expand(part)) if own else [req]
print("\n".join(dict.fromkeys(expand("all"))))
PY
}
# a venv with everything but haarvol itself: it builds nothing in the source tree, so it may
# be installed while tests run there (haarvol follows with install_haarvol)
make_deps_venv() {
    local python=$1 numpy_spec=$2 venv=$3
    "$python" -m venv "$venv"
    "$venv/bin/python" -m pip install -q --upgrade pip
    mapfile -t requirements < <(all_requirements)
    "$venv/bin/python" -m pip install -q "numpy>=1.26" "${requirements[@]}" "$numpy_spec"
}
install_haarvol() {
    "$1/bin/python" -m pip install -q --no-deps -e .
}
run_pytest() {
    local venv=$1
    shift
    echo "== $("$venv/bin/python" --version) with numpy $("$venv/bin/python" -c 'import numpy; print(numpy.__version__)') in $venv"
    # HAARVOL_FUZZ_SECONDS: the random fuzz of tests/reliability/test_fuzz_random.py, per interpreter
    HAARVOL_STRICT_SKIPS=1 HAARVOL_FUZZ_SECONDS="${HAARVOL_FUZZ_SECONDS:-30}" "$venv/bin/python" -m pytest --durations=25 "$@"
}
# a background step's log is shown only when it fails
await() {
    local pid=$1 log=$2
    wait "$pid" || { cat "$log"; exit 1; }
}

make_venv python3 "numpy>=1.26,<2" .venv-test-py311

# The Blender LTS releases: the add-on's bpy tests again, a subset, on bpy 4.2 and 4.5
# (Python 3.11, numpy 1.26). The extension's wheels (haarvol and what it bundles) are built
# once with the 3.11 venv; each LTS venv is that release's bpy, numpy, pytest, the bundled
# wheels but haarvol's, and haarvol as the 3.11 venv's editable install of this checkout (the
# same interpreter, its C kernels built in place in core/: no second compile; and, as an
# editable install, it never shadows the haarvol wheel inside the installed extension). Each
# release's own extension builder zips the wheels and the zip is installed
# (HAARVOL_EXTENSION_WHEELS, tests/blender/test_extension.py).
# The bpy 4.2 wheel has no openvdb module: there the volume target writes with haarvol's
# numpy writer, and the tests that read .vdb files back with openvdb are left out (4.5 and
# 5.x run them; tests/io/test_vdb_file.py checks the numpy writer against OpenVDB 12).
LTS_COMMON="tests/blender/test_addon.py::test_register_and_unregister_twice
    tests/blender/test_addon.py::test_each_refinement_updates_the_plane_images
    tests/blender/test_lts.py tests/blender/test_extension.py"
LTS_45="$LTS_COMMON tests/blender/test_addon.py::test_load_preview_builds_the_objects
    tests/blender/test_addon.py::test_each_refinement_halves_the_voxels_and_loads_the_store_level
    tests/blender/test_ui_slices.py"
LTS_42="$LTS_COMMON tests/blender/test_addon.py::test_load_preview_builds_the_objects
    tests/blender/test_addon.py::test_renders_are_not_empty_and_their_error_falls_level_by_level[VOLUME]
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
make_lts_venvs() {
    local lts=$1 venv42 venv45
    lts_venv 4.2 .venv-bpy42 "$lts/wheels" >"$lts/venv-4.2.log" 2>&1 &
    venv42=$!
    lts_venv 4.5 .venv-bpy45 "$lts/wheels" >"$lts/venv-4.5.log" 2>&1 &
    venv45=$!
    await "$venv42" "$lts/venv-4.2.log"
    await "$venv45" "$lts/venv-4.5.log"
}

# The other environments are installed while the first suite runs: their pip installs wait
# on the network and on unpacking more than on the CPU (this was 10 of a 40-minute run when
# each install waited for the tests before it). What builds in the source tree (the
# extension's wheels, haarvol's editable installs) runs before or after the suite, never
# during it: the suite builds the extension there too.
began=$SECONDS
lts=$(mktemp -d)
trap 'rm -rf "$lts"' EXIT
# HAARVOL_LTS=0 leaves the LTS releases out (a quick local run)
if [ "${HAARVOL_LTS:-1}" != 0 ]; then
    .venv-test-py311/bin/python blender_addon/build.py --wheel-dir "$lts/wheels" --output-dir "$lts/dist" \
        >"$lts/build.log" 2>&1 || { cat "$lts/build.log"; exit 1; }
    make_lts_venvs "$lts" >"$lts/lts.log" 2>&1 &
    venvs_lts=$!
fi
python313=$(find_python313 || true)
if [ -n "$python313" ]; then
    make_deps_venv "$python313" "numpy>=2.2" .venv-test-py313 >"$lts/venv-3.13.log" 2>&1 &
    venv313=$!
fi

echo "== lint (ruff) and types (mypy: strict on haarvol and haarvol.io)"
.venv-test-py311/bin/python -m ruff check core io blender_addon tests samples
PYTHON=.venv-test-py311/bin/python ./tests/typecheck.sh
run_pytest .venv-test-py311 "$@"

if [ "${HAARVOL_LTS:-1}" != 0 ]; then
    await "$venvs_lts" "$lts/lts.log"
    echo "== the LTS venvs were ready $((SECONDS - began)) s after the first suite began installing"
    lts_tests 4.2 .venv-bpy42 "$lts/wheels" "$LTS_42"
    lts_tests 4.5 .venv-bpy45 "$lts/wheels" "$LTS_45"
fi
if [ -n "$python313" ]; then
    await "$venv313" "$lts/venv-3.13.log"
    install_haarvol .venv-test-py313
    # tests/bench runs haarvol bench --quick, section by section (4 minutes): it measures the
    # library that the rest of the suite checks on this interpreter, so it runs on 3.11 only
    run_pytest .venv-test-py313 --ignore=tests/bench "$@"
else
    echo "== no Python 3.13 on this machine: the numpy 2 run is left out"
fi
