"""Packaging: the extension zip builds without a Blender binary, installs with
``bpy.ops.extensions.package_install_files`` and registers from there."""

from __future__ import annotations

import importlib.metadata
import os
import re
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
ADDON = REPO / "blender_addon"
# the bpy wheels before 4.4 (the 4.2 LTS) bundle no openvdb module: the installed zip streams
# through the plane target there (tests/blender/test_lts.py checks the volume target's message)
BPY = tuple(int(v) for v in importlib.metadata.version("bpy").split(".")[:2])
TARGET = "VOLUME" if BPY >= (4, 4) else "PLANES"


@pytest.fixture(scope="module")
def extension_zip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("extension")
    # HAARVOL_EXTENSION_WHEELS: wheels built once for this Python (tests/run.sh's LTS step), so
    # that each Blender release's own extension builder makes its zip without pip
    wheels = os.environ.get("HAARVOL_EXTENSION_WHEELS")
    reuse = ["--wheels-from", wheels] if wheels else ["--wheel-dir", str(out / "wheels")]
    result = subprocess.run([sys.executable, str(ADDON / "build.py"), "--output-dir", str(out / "dist"), *reuse],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    (zip_path,) = (out / "dist").glob("haarvol-*.zip")
    return zip_path


def test_the_zip_holds_the_extension_and_its_wheels(extension_zip: Path) -> None:
    tag = f"py{sys.version_info[0]}{sys.version_info[1]}"
    assert extension_zip.name.startswith("haarvol-0.1.0-" + tag)
    with zipfile.ZipFile(extension_zip) as archive:
        names = set(archive.namelist())
        manifest = tomllib.loads(archive.read("blender_manifest.toml").decode())
    for name in ("__init__.py", "props.py", "panel.py", "operators.py", "session.py", "targets/volume.py",
                 "targets/planes.py"):
        assert name in names
    assert "build.py" not in names and not any(n.startswith("dist/") for n in names)
    assert manifest["id"] == "haarvol" and manifest["type"] == "add-on"
    assert set(manifest["permissions"]) == {"files", "network"}
    assert manifest["blender_version_min"] == ("4.2.0" if sys.version_info[:2] == (3, 11) else "5.1.0")
    wheels = manifest["wheels"]
    assert {w.removeprefix("./") for w in wheels} == {n for n in names if n.endswith(".whl")}
    projects = {re.split("-", Path(w).name)[0].lower() for w in wheels}
    assert {"haarvol", "zarr", "numcodecs", "google_crc32c", "fsspec", "aiohttp"} <= projects
    assert "numpy" not in projects                      # Blender provides numpy
    haarvol_wheel = next(w for w in wheels if Path(w).name.startswith("haarvol-"))
    assert f"cp{sys.version_info[0]}{sys.version_info[1]}" in haarvol_wheel   # with its C kernel, for this Python


def test_the_checked_in_manifest_is_the_python_311_one() -> None:
    manifest = tomllib.loads((ADDON / "blender_manifest.toml").read_text())
    assert manifest["blender_version_min"] == "4.2.0"
    assert set(manifest["permissions"]) == {"files", "network"}
    assert any(Path(w).name.startswith("haarvol-") for w in manifest["wheels"])
    assert all("cp313" not in w for w in manifest["wheels"])


def test_imports_inside_the_extension_are_relative() -> None:
    # installed, the package is bl_ext.<repo>.haarvol: an absolute import of blender_addon would not resolve.
    # Its import graph and that only it imports bpy: tests/architecture/test_import_graph.py
    for path in ADDON.rglob("*.py"):
        if path.name == "build.py":
            continue
        text = path.read_text()
        assert not re.search(r"^\s*(from|import)\s+blender_addon\b", text, re.M), path


def test_the_zip_installs_and_registers_from_the_extension(bpy_case, extension_zip, aniso, tmp_path) -> None:
    user = tmp_path / "user"
    out = bpy_case("install_zip", zip_path=str(extension_zip), store=aniso.url, _user=str(user), target=TARGET)
    assert out["module"] == "bl_ext.user_default.haarvol" and out["enabled"]
    assert out["panel"] and out["panel_module"].startswith("bl_ext.user_default.haarvol")
    assert not out["blender_addon_loaded"]              # nothing came from the checkout
    assert "extensions" in out["haarvol_file"]          # haarvol came from the bundled wheel
    assert out["operators"] == ["load_preview", "refine_one", "refine_to_target", "cancel", "clear_cache",
                                "inspect"]
    assert out["load"] == ["FINISHED"] and out["level"] == aniso.levels
    assert out["children"] == (["VOLUME"] if TARGET == "VOLUME" else ["MESH"] * 3)
    # a new Blender process enables the installed extension again
    again = bpy_case("install_zip", zip_path=str(extension_zip), store=aniso.url, _user=str(user),
                     fresh_process=True, target=TARGET)
    assert again["enabled"] and again["panel"] and again["level"] == aniso.levels
