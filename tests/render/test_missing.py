"""What happens without a GL context or without moderngl, and what importing costs."""

from __future__ import annotations

import os
import subprocess
import sys

from .conftest import SAMPLE_VOLS


def _python(code: str, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**os.environ, **env})


def test_importing_haarvol_and_its_render_package_loads_no_gl() -> None:
    result = _python(
        "import sys, haarvol, haarvol.cli\n"
        "haarvol.cli.parser()\n"
        "assert 'haarvol.render' not in sys.modules  # the other commands work without it\n"
        "from haarvol.render import Camera, TransferFunction, render_reference\n"
        "bad = [m for m in ('moderngl', 'glcontext', 'PIL') if m in sys.modules]\n"
        "assert not bad, bad\n")
    assert result.returncode == 0, result.stderr


def test_no_egl_library_gives_a_clear_error() -> None:
    # glcontext loads the EGL library named by this variable: a missing one is what a
    # machine without libegl1 looks like
    result = _python(
        "from haarvol.render import Renderer, NoGLContextError\n"
        "from haarvol.errors import MissingDependencyError\n"
        "try:\n"
        "    Renderer((8, 8))\n"
        "except NoGLContextError as exc:\n"
        "    assert isinstance(exc, MissingDependencyError)\n"
        "    print(exc)\n"
        "else:\n"
        "    raise SystemExit('no error')\n",
        GLCONTEXT_LINUX_LIBEGL="/nonexistent/libEGL.so.1")
    assert result.returncode == 0, result.stderr + result.stdout
    message = result.stdout
    assert "no OpenGL context could be made through EGL" in message
    assert "apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1" in message
    assert "pip install 'haarvol[render]'" in message


def test_the_command_reports_it_too(tmp_path) -> None:
    result = subprocess.run([sys.executable, "-m", "haarvol.cli", "render", str(SAMPLE_VOLS), "-o",
                             str(tmp_path / "x.png")], capture_output=True, text=True, timeout=120,
                            env={**os.environ, "GLCONTEXT_LINUX_LIBEGL": "/nonexistent/libEGL.so.1"})
    assert result.returncode == 2
    assert result.stderr.startswith("haarvol render: error: no OpenGL context")
    assert "libegl-mesa0" in result.stderr


def test_no_moderngl_names_the_extra() -> None:
    result = _python(
        "import sys\n"
        "sys.modules['moderngl'] = None  # as if not installed\n"
        "from haarvol.render import Renderer\n"
        "from haarvol.errors import MissingDependencyError\n"
        "try:\n"
        "    Renderer((8, 8))\n"
        "except MissingDependencyError as exc:\n"
        "    print(exc)\n")
    assert result.returncode == 0, result.stderr
    assert "needs moderngl" in result.stdout and "pip install 'haarvol[render]'" in result.stdout
