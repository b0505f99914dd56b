"""Fixtures of the renderer tests: one small GL context for the session.

The only skip allowed here is "no GL context could be made" (no EGL library or Mesa
driver), and every test that uses the ``gl`` fixture is marked ``gpu`` so that strict
mode (``HAARVOL_STRICT_SKIPS=1``) lets that skip through and fails any other. A missing
moderngl is *not* skipped: it fails, naming ``pip install 'haarvol[render]'``.
"""

from __future__ import annotations

from pathlib import Path

import pytest

SAMPLES = Path(__file__).resolve().parents[2] / "samples" / "data"
SAMPLE_VOLS = SAMPLES / "colin27_t1.vols"


@pytest.fixture(scope="session")
def gl():
    from haarvol.render.gl import NoGLContextError, Renderer

    try:
        renderer = Renderer((32, 32))
    except NoGLContextError as exc:
        pytest.skip(f"no OpenGL context: {exc}")
    yield renderer
    renderer.release()


@pytest.fixture(scope="session")
def colin27():
    """The real sample, ``(181, 217, 181)`` uint8, 1 mm."""
    from haarvol.io.sources.formats import open_volume

    return open_volume(SAMPLE_VOLS)[...]


@pytest.fixture(scope="session")
def colin27_store(tmp_path_factory):
    """The real sample encoded into a progressive store (3 levels, ~1.5 s)."""
    import haarvol

    path = tmp_path_factory.mktemp("render") / "colin27.zarr"
    haarvol.encode(str(SAMPLE_VOLS), str(path))
    return path
