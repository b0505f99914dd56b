"""The command line starts light: ``haarvol info FILE.vol``, ``--help`` and ``--version``
import none of the heavy optional backends, and ``info`` of a volume file none of the
store's stack either (each command imports only its own module). Every check runs in a
fresh interpreter, so what an earlier test imported does not count."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from haarvol.io.sources.vol import create_vol

HEAVY = ("zarr", "dask", "distributed", "numcodecs", "PIL", "nibabel", "pydicom", "fsspec", "aiohttp", "requests",
         "moderngl", "pyvista", "vtk", "imagecodecs", "OpenImageIO", "pxr", "bpy", "matplotlib")
# haarvol's own modules that a volume file's info does not need (the store, codecs, encoder, exports)
STORE_STACK = ("haarvol.store.bytes", "haarvol.store.chunks", "haarvol.codecs", "haarvol.encoder", "haarvol.stream",
               "haarvol.io.exports", "haarvol.render", "haarvol.transform", "haarvol.cli.store", "http.client")


def _python(code: str) -> str:
    """What ``code`` prints, run in a fresh interpreter (which must succeed)."""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    return result.stdout


def _loaded_after(argv: list[str]) -> set[str]:
    """The modules ``haarvol ARGV`` left in ``sys.modules``."""
    return set(_python(f"import sys\nfrom haarvol.cli import main\ntry:\n    main({argv!r})\nexcept SystemExit:\n"
                       "    pass\nprint('\\n'.join(sys.modules))").split())


def _heavy(modules: set[str], names: tuple[str, ...]) -> list[str]:
    return sorted(m for m in modules if any(m == n or m.startswith(n + ".") for n in names))


@pytest.fixture(scope="module")
def vols(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("start") / "small.vols"
    with create_vol(path, (6, 5, 4)) as writer:
        writer.write_box((0, 0, 0), np.arange(120, dtype=np.uint8).reshape(6, 5, 4))
    return path


def test_info_of_a_volume_file_loads_no_backend_and_no_store_code(vols: Path) -> None:
    modules = _loaded_after(["info", str(vols)])
    assert "haarvol.cli.volume" in modules and "haarvol.volume.ops" in modules  # it did run
    assert _heavy(modules, HEAVY) == []
    assert _heavy(modules, STORE_STACK) == []


@pytest.mark.parametrize("argv", [["--help"], ["--version"], [], ["info", "--help"]])
def test_help_and_version_load_no_backend(argv: list[str]) -> None:
    modules = _loaded_after(argv)
    assert "haarvol.cli" in modules
    assert _heavy(modules, HEAVY) == []


def test_version_and_command_help_load_only_what_they_show() -> None:
    assert _heavy(_loaded_after(["--version"]), ("haarvol.cli.volume", "haarvol.cli.store", "numpy")) == []
    assert _heavy(_loaded_after(["info", "--help"]), ("haarvol.cli.store", "haarvol.cli.export")) == []


def test_import_haarvol_is_light_and_every_public_name_resolves() -> None:
    code = ("import sys, haarvol\nlight = sorted(m for m in sys.modules if m.startswith('haarvol.'))\n"
            "names = [getattr(haarvol, n) for n in haarvol.__all__]\n"
            "assert haarvol.verify.__module__ == 'haarvol.store.verify'\n"
            "assert haarvol.encode.__module__ == 'haarvol.encoder.runner'\n"
            "assert callable(haarvol.forward) and haarvol.Plan.__name__ == 'Plan'\n"
            "print(light)")
    assert _python(code).strip() == "['haarvol._version', 'haarvol.errors']"
