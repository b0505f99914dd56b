"""Build the HaarVol extension zip, without a Blender binary.

    python blender_addon/build.py [--output-dir dist] [--no-network] [--wheels-from DIR]

Run it with the Python of the Blender it is for (3.11 for Blender 4.2 to 5.0, 3.13 for
5.1 and later; the bpy module of that Python provides Blender's own extension builder):

1. ``pip wheel`` builds the haarvol wheel (with its C kernel, for this interpreter and
   platform) and the wheels of what haarvol needs besides numpy, which Blender ships:
   zarr, numcodecs, crc32c (google-crc32c), fsspec and aiohttp (stores over HTTP),
   and what those need, at the versions installed here (so that what is bundled is what
   was tested), into ``blender_addon/wheels/``;
2. the extension's files and those wheels are staged with the manifest's ``wheels``
   list, ``platforms`` and Blender version range rewritten for what was built (the
   checked-in manifest lists the Python 3.11 / Linux set);
3. ``blender_ext.py build`` (``bpy/5.x/scripts/addons_core/bl_pkg/cli/`` in the bpy
   wheel) validates the manifest and writes ``haarvol-VERSION-pyXY-PLATFORM.zip``.

``--wheels-from DIR`` skips step 1 and bundles the wheels a former build left in ``DIR``:
one set serves every Blender of one Python (4.2, 4.5 and 5.0 on 3.11), each zipped by
that release's own builder.

Install the zip in Blender (Edit > Preferences > Get Extensions > Install from Disk),
or with ``blender --command extension install-file -r user_default ZIP``, or from
Python with ``bpy.ops.extensions.package_install_files(filepath=ZIP, repo="user_default")``.
"""

from __future__ import annotations

import argparse
import glob
import importlib.metadata
import importlib.util
import re
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
WHEELS = HERE / "wheels"
# what the extension bundles besides haarvol (numpy comes with Blender)
REQUIREMENTS = ("zarr", "numcodecs", "google-crc32c", "fsspec", "aiohttp")
NOT_BUNDLED = {"numpy", "haarvol"}
# this folder's build and benchmark tooling; every other .py file (and the manifest) is the extension
TOOLING = ("build.py", "bench.py")
# Blender versions per bundled Python (the wheels are built for one CPython)
BLENDER_RANGE = {(3, 11): ("4.2.0", "5.1.0"), (3, 13): ("5.1.0", None)}


def extension_files() -> list[str]:
    """The extension's own files, relative to this folder: its modules (a new target
    module is bundled as it is added) and the manifest."""
    modules = [p.relative_to(HERE).as_posix() for p in sorted(HERE.rglob("*.py"))]
    return [m for m in modules if m not in TOOLING and not m.startswith("wheels/")] + ["blender_manifest.toml"]


def blender_ext() -> Path:
    """``blender_ext.py`` from the installed bpy wheel (newest Blender version first)."""
    spec = importlib.util.find_spec("bpy")
    roots = [Path(p) for p in (spec.submodule_search_locations or [])] if spec is not None else []
    for root in roots:
        found = sorted(glob.glob(str(root / "[0-9]*" / "scripts" / "addons_core" / "bl_pkg" / "cli" /
                                     "blender_ext.py")), reverse=True)
        if found:
            return Path(found[0])
    raise SystemExit("build.py: blender_ext.py not found: install Blender as a module for this Python "
                     "(pip install bpy: 5.0 for Python 3.11, 5.3 for Python 3.13)")


def pins() -> list[str]:
    """The requirements at the versions installed here (unpinned when not installed)."""
    out = []
    for name in REQUIREMENTS:
        try:
            out.append(f"{name}=={importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            out.append(name)
    return out


def pip(*args: str) -> None:
    command = [sys.executable, "-m", "pip", *args]
    print("+", " ".join(command), flush=True)
    subprocess.run(command, check=True)


def build_wheels(no_network: bool = False, folder: Path = WHEELS) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob("*.whl"):
        old.unlink()
    extra = ["--no-index"] if no_network else []
    pip("wheel", "--quiet", "--no-deps", "--wheel-dir", str(folder), *extra, str(REPO))
    # numpy must not be bundled, yet pip wants it to resolve zarr and numcodecs: pin it to
    # the installed one so it is not downloaded afresh, then leave its wheel out
    constraint = Path(tempfile.mkdtemp()) / "constraints.txt"
    constraint.write_text(f"numpy=={importlib.metadata.version('numpy')}\n")
    pip("wheel", "--quiet", "--wheel-dir", str(folder), "--constraint", str(constraint), *extra, *pins())
    shutil.rmtree(constraint.parent, ignore_errors=True)
    wheels = []
    for wheel in sorted(folder.glob("*.whl")):
        name = re.split(r"-", wheel.name)[0].lower().replace("_", "-")
        if name in NOT_BUNDLED - {"haarvol"}:
            wheel.unlink()
            continue
        wheels.append(wheel)
    if not any(w.name.startswith("haarvol-") for w in wheels):
        raise SystemExit("build.py: pip built no haarvol wheel")
    return wheels


def platform_tag() -> str:
    """Blender's name for this platform (``linux-x64``, ``macos-arm64``, ``windows-x64``...)."""
    plat = sysconfig.get_platform()
    if plat.startswith("linux"):
        return "linux-arm64" if plat.endswith(("aarch64", "arm64")) else "linux-x64"
    if plat.startswith("macosx"):
        return "macos-arm64" if plat.endswith("arm64") else "macos-x64"
    return "windows-arm64" if "arm64" in plat else "windows-x64"


def manifest_for(text: str, wheels: list[Path]) -> str:
    """The checked-in manifest with ``wheels``, ``platforms`` and the Blender version
    range of what was built."""
    listed = ",\n".join(f'  "./wheels/{w.name}"' for w in wheels)
    text, count = re.subn(r"(?ms)^wheels\s*=\s*\[.*?\]", f"wheels = [\n{listed},\n]", text)
    if count != 1:
        raise SystemExit("build.py: blender_manifest.toml has no wheels = [...] list to fill")
    text = re.sub(r'(?m)^platforms\s*=.*$', f'platforms = ["{platform_tag()}"]', text)
    low, high = BLENDER_RANGE.get(sys.version_info[:2], ("4.2.0", None))
    text = re.sub(r'(?m)^blender_version_min\s*=.*$', f'blender_version_min = "{low}"', text)
    text = re.sub(r'(?m)^blender_version_max\s*=.*\n', "", text)
    if high is not None:
        text = text.replace(f'blender_version_min = "{low}"\n',
                            f'blender_version_min = "{low}"\nblender_version_max = "{high}"\n')
    return text


def built_wheels(folder: Path) -> list[Path]:
    """The wheels a former :func:`build_wheels` left in ``folder`` (numpy never among them)."""
    wheels = [w for w in sorted(folder.glob("*.whl"))
              if re.split(r"-", w.name)[0].lower().replace("_", "-") not in NOT_BUNDLED - {"haarvol"}]
    if not any(w.name.startswith("haarvol-") for w in wheels):
        raise SystemExit(f"build.py: {folder} holds no haarvol wheel (build it there with --wheel-dir first)")
    return wheels


def build(output_dir: Path, no_network: bool = False, wheel_dir: Path = WHEELS, wheels_from: Path | None = None
          ) -> Path:
    """The zip in ``output_dir``: wheels built into ``wheel_dir``, or those in ``wheels_from``
    as they are (one set for every Blender of this Python: each release's own extension
    builder then validates and zips it, without pip)."""
    wheels = built_wheels(wheels_from) if wheels_from is not None else build_wheels(no_network, wheel_dir)
    manifest = (HERE / "blender_manifest.toml").read_text()
    found = re.search(r'(?m)^version\s*=\s*"([^"]+)"', manifest)
    if found is None:
        raise SystemExit("build.py: blender_manifest.toml has no version = \"...\" line")
    version = found.group(1)
    staging = Path(tempfile.mkdtemp(prefix="haarvol-extension-"))
    try:
        for name in extension_files():
            (staging / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(HERE / name, staging / name)
        (staging / "wheels").mkdir()
        for wheel in wheels:
            shutil.copy2(wheel, staging / "wheels" / wheel.name)
        (staging / "blender_manifest.toml").write_text(manifest_for(manifest, wheels))
        output_dir.mkdir(parents=True, exist_ok=True)
        tag = f"py{sys.version_info[0]}{sys.version_info[1]}-{platform_tag()}"
        out = output_dir / f"haarvol-{version}-{tag}.zip"
        if out.exists():
            out.unlink()
        command = [sys.executable, str(blender_ext()), "build", "--source-dir", str(staging),
                   "--output-filepath", str(out)]
        print("+", " ".join(command), flush=True)
        subprocess.run(command, check=True)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    if not out.is_file():
        raise SystemExit(f"build.py: blender_ext.py did not write {out}")
    print(f"built {out} ({out.stat().st_size / 1e6:.1f} MB, {len(wheels)} wheels)")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--output-dir", type=Path, default=REPO / "dist", help="where the zip goes (dist/)")
    parser.add_argument("--wheel-dir", type=Path, default=WHEELS, help="where pip puts the wheels "
                        "(blender_addon/wheels/)")
    parser.add_argument("--no-network", action="store_true",
                        help="build from pip's cache and --find-links only (pip --no-index)")
    parser.add_argument("--wheels-from", type=Path, default=None,
                        help="bundle the wheels a former build left in this folder instead of running pip")
    args = parser.parse_args(argv)
    build(args.output_dir.resolve(), args.no_network, args.wheel_dir.resolve(),
          args.wheels_from.resolve() if args.wheels_from is not None else None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
