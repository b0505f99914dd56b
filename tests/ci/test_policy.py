"""The suite's own guard rails: strict skips, and bpy never imported by the core."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parents[1]

SKIPPING = '''
import pytest

def test_plain_skip():
    pytest.skip("a missing dependency")

@pytest.mark.gpu
def test_gpu_skip():
    pytest.skip("no GPU here")

def test_passes():
    assert True
'''


def _run_pytest(folder: Path, strict: bool) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, HAARVOL_STRICT_SKIPS="1" if strict else "0")
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-o", "markers=gpu: needs a GPU",
         str(folder)],
        capture_output=True, text=True, env=env, cwd=folder, timeout=120,
    )


def test_strict_mode_fails_a_non_gpu_skip_only(tmp_path: Path) -> None:
    shutil.copy(TESTS / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_sample.py").write_text(SKIPPING)
    strict = _run_pytest(tmp_path, strict=True)
    assert strict.returncode == 1, strict.stdout
    assert "1 failed, 1 passed, 1 skipped" in strict.stdout, strict.stdout
    assert "test_plain_skip" in strict.stdout
    relaxed = _run_pytest(tmp_path, strict=False)
    assert relaxed.returncode == 0, relaxed.stdout
    assert "1 passed, 2 skipped" in relaxed.stdout, relaxed.stdout


def test_importing_haarvol_loads_neither_bpy_nor_heavy_backends() -> None:
    code = (
        "import sys, haarvol, haarvol.io, haarvol.io.sources.formats, haarvol.cli\n"
        "bad = [m for m in ('bpy', 'openvdb', 'pxr', 'OpenImageIO', 'zarr', 'moderngl', 'pyvista', 'dask')"
        " if m in sys.modules]\n"
        "print(bad)\n"
        "assert not bad, bad\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr


def test_haarvol_io_does_not_shadow_the_standard_library_io() -> None:
    import io

    import haarvol.io

    assert io.__name__ == "io" and hasattr(io, "BytesIO")
    assert haarvol.io.__name__ == "haarvol.io"
    assert Path(haarvol.io.__file__).parent.name == "io"
