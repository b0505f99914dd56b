"""What the Blender tests share: small stores, and a runner for bpy code in a process of
its own.

Every test that needs ``bpy`` runs its case (a function in ``bpy_cases.py``) in a fresh
Python process: Blender's state starts clean each time, and bpy's bundled ``pxr`` and
OpenImageIO never meet usd-core's or PyPI's, which other test folders load into the
pytest process. Each process gets its own ``BLENDER_USER_RESOURCES`` (Blender writes
nothing under ``~/.config/blender``). A case returns a JSON-able dict that the test
asserts on; an exception in the case fails the test with the child's traceback.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

import haarvol
from haarvol.io.sources.writers import create_writer
from haarvol.volume.phantom import shepp_logan

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
SAMPLE = REPO / "samples" / "data" / "colin27_t1.vols"
CASES = HERE / "bpy_cases.py"

# three distinct axis lengths and spacings, so that any swap of z and x shows
ANISO_SHAPE = (20, 28, 36)
ANISO_SPACING = (2.0, 1.5, 1.0)


@dataclass
class Store:
    url: str
    source: str           # the volume file it was encoded from
    levels: int
    shape: tuple[int, int, int]
    spacing: tuple[float, float, float]


@pytest.fixture(scope="session")
def aniso(tmp_path_factory: pytest.TempPathFactory) -> Store:
    """A 20x28x36 int16 CT phantom, spacing (2, 1.5, 1) mm, as a NIfTI file and its store (2 levels)."""
    folder = tmp_path_factory.mktemp("aniso")
    data = shepp_logan(ANISO_SHAPE)
    nii = folder / "phantom.nii"
    with create_writer(nii, data.shape, data.dtype, spacing=ANISO_SPACING) as writer:
        writer.write_box((0, 0, 0), data)
    meta = haarvol.encode(nii, folder / "phantom.zarr", levels=2)
    assert tuple(meta.spacing) == ANISO_SPACING
    return Store(str(folder / "phantom.zarr"), str(nii), meta.levels, ANISO_SHAPE, ANISO_SPACING)


@pytest.fixture(scope="session")
def colin(tmp_path_factory: pytest.TempPathFactory) -> Store:
    """The 181x217x181 uint8 Colin27 T1 MRI sample, 3 levels."""
    folder = tmp_path_factory.mktemp("colin")
    meta = haarvol.encode(SAMPLE, folder / "colin.zarr")
    return Store(str(folder / "colin.zarr"), str(SAMPLE), meta.levels, tuple(meta.shape[:3]), tuple(meta.spacing))


def run_bpy(case: str, tmp_path: Path, timeout: float = 240, **arguments) -> dict:
    """Run ``bpy_cases.CASE(work, **arguments)`` in a new Python process with bpy; its dict
    (with ``_console=True``, plus the process's ``_stdout`` and ``_stderr``)."""
    work = tmp_path / f"work-{case}"
    work.mkdir(parents=True, exist_ok=True)
    user = Path(arguments.pop("_user", work / "blender-user"))  # share one between cases with _user=
    user.mkdir(parents=True, exist_ok=True)
    console = bool(arguments.pop("_console", False))
    # TMPDIR: an unsaved scene's cache (the temporary folder's haarvol_cache) stays in the test's folder
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(user), PYTHONUNBUFFERED="1", TMPDIR=str(work))
    env.pop("PYTHONPATH", None)
    result_file = work / "result.json"
    process = subprocess.run([sys.executable, str(CASES), case, str(work), json.dumps(arguments)],
                             capture_output=True, text=True, env=env, cwd=work, timeout=timeout)
    output = f"--- stdout\n{process.stdout[-6000:]}\n--- stderr\n{process.stderr[-6000:]}"
    assert process.returncode == 0, f"case {case} failed (exit {process.returncode})\n{output}"
    assert result_file.is_file(), f"case {case} wrote no result\n{output}"
    result = json.loads(result_file.read_text())
    if console:
        result.update(_stdout=process.stdout, _stderr=process.stderr)
    return result


@pytest.fixture
def bpy_case(tmp_path: Path):
    def run(case: str, **arguments) -> dict:
        return run_bpy(case, tmp_path, **arguments)

    return run

