"""The GL renderer against the numpy reference, on llvmpipe (or a GPU) through EGL.

Tolerances, measured here (Mesa 22.3 llvmpipe, RGBA32F framebuffer, 16-bit and float
textures): GL agrees with the reference to <= 1e-5 on every pixel whose centre is off
the planes' polygon edges (float32 shader arithmetic against float64; 2.2e-6 on
axis-aligned views, <= 9.6e-6 on rotated ones). On an edge, coverage is the rasteriser's
call (llvmpipe snaps vertices to 1/256 pixel), so one sample more or fewer is no error:
those pixels are found by rendering the reference with the box grown and shrunk by a
sliver, and only bounded in number (measured: <= 0.2% of the pixels). Tests allow 2e-5
(twice the worst measured) and 2% of the pixels on edges. Jitter changes none of this:
both renderers read the same float32 offset table and move each sample by the same
formula, so the jittered images agree to the same bound (measured <= 4.4e-6).
"""

from __future__ import annotations

import numpy as np
import pytest

from haarvol.errors import InvalidInputError, UnsupportedDtypeError
from haarvol.render.camera import Camera
from haarvol.render.reference import composite_along_axis, render_reference
from haarvol.render.transfer import TransferFunction, correct_opacity, preset
from haarvol.volume.phantom import shepp_logan

pytestmark = pytest.mark.gpu  # the gl fixture skips only when no GL context can be made

TOLERANCE = 2e-5
EDGE_FRACTION = 0.02
MRI = TransferFunction.from_points([(0, 0, 0, 0, 0), (0.3, 0.4, 0.3, 0.2, 0.02), (1, 1, 0.9, 0.8, 0.15)])


def _volumes() -> dict[str, tuple[np.ndarray, object]]:
    rng = np.random.default_rng(7)
    smooth = np.fromfunction(lambda z, y, x: np.sin(x / 3) * np.cos(y / 4) + z / 20, (12, 14, 16))
    rgba = rng.integers(0, 256, (10, 12, 14, 4), dtype=np.uint8)
    rgba[..., 3] //= 4
    return {
        "uint8 noise": (rng.integers(0, 256, (12, 14, 16), dtype=np.uint8), MRI),
        "int16 CT phantom": (shepp_logan((16, 18, 14)), preset("ct")),
        "float32 smooth": (smooth.astype(np.float32), MRI),
        "uint8 RGBA": (rgba, None),
    }


VOLUMES = _volumes()
CAMERAS = {"orthographic": Camera(30, 20), "perspective": Camera(-125, -35, projection="perspective")}


def _compare(gl_image: np.ndarray, args: dict, margin: float) -> tuple[float, float, float]:
    """Max error off polygon edges, the fraction of pixels off by more than the
    tolerance (all on edges), and the mean error."""
    reference = render_reference(**args)
    grown = render_reference(**args, margin=margin)
    shrunk = render_reference(**args, margin=-margin)
    edge = np.abs(grown - shrunk).max(axis=-1) > 0
    diff = np.abs(gl_image - reference)
    off_edge = diff[~edge].max() if (~edge).any() else 0.0
    return float(off_edge), float((diff.max(axis=-1) > TOLERANCE).mean()), float(diff.mean())


@pytest.mark.parametrize("jitter", [True, False], ids=["jittered", "fixed depths"])
@pytest.mark.parametrize("method", ["planes3d", "stacks2d"])
@pytest.mark.parametrize("view", sorted(CAMERAS))
@pytest.mark.parametrize("name", sorted(VOLUMES))
def test_gl_matches_the_reference_on_rotated_views(gl, name: str, view: str, method: str, jitter: bool) -> None:
    volume, transfer = VOLUMES[name]
    size = (40, 32)
    gl.resize(size)
    args = dict(volume=volume, spacing=(2.0, 1.0, 0.6), transfer=transfer, camera=CAMERAS[view], size=size,
                method=method, planes=24, jitter=jitter)
    image = gl.render(volume, (2.0, 1.0, 0.6), transfer=transfer, camera=CAMERAS[view], method=method, planes=24,
                      jitter=jitter)
    assert image.shape == (32, 40, 4) and image.dtype == np.float32
    assert image[..., 3].max() > 0.05                        # something was drawn
    off_edge, disagreeing, mean = _compare(image, args, margin=0.02)
    assert off_edge <= TOLERANCE, (off_edge, disagreeing)
    assert disagreeing <= EDGE_FRACTION
    assert mean <= 1e-3                                     # measured <= 9e-5, all of it on edges
    # the bound can tell the two samplings apart: the other one is off by 0.04..0.28 (measured)
    other = render_reference(**{**args, "jitter": not jitter})
    assert np.abs(image - other).max() > 100 * TOLERANCE


@pytest.mark.parametrize("method", ["planes3d", "stacks2d"])
def test_axis_aligned_views_are_exact_slice_compositing(gl, method: str) -> None:
    volume = np.random.default_rng(2).integers(0, 256, (12, 20, 24), dtype=np.uint8)
    sp = (2.0, 0.75, 0.75)
    nz, ny, nx = volume.shape
    tf = MRI.resolved(volume)
    gl.resize((nx, ny))
    top = gl.render(volume, sp, transfer=tf, camera=Camera(-90, 90, ortho_height=ny * 0.75), method=method, planes=nz,
                    jitter=False)
    expected = composite_along_axis(volume, sp, tf, axis=0)[::-1]     # row 0 is the top: y high
    assert np.abs(top - expected).max() <= TOLERANCE
    gl.resize((ny, nz))
    side = gl.render(volume, (0.75, 0.75, 2.0), transfer=tf, camera=Camera(0, 0, ortho_height=nz * 0.75),
                     method=method, planes=nx, jitter=False)
    expected = composite_along_axis(volume, (0.75, 0.75, 2.0), tf, axis=2)[::-1]
    assert np.abs(side - expected).max() <= TOLERANCE


@pytest.mark.parametrize("method", ["planes3d", "stacks2d"])
def test_opacity_correction_keeps_fog_constant_over_plane_counts(gl, method: str) -> None:
    fog = TransferFunction(np.tile(np.array([[1.0, 0.5, 0.25, 0.1]], np.float32), (2, 1)), low=0, high=1, unit=1.0)
    alpha = correct_opacity(float(np.float32(0.1)), 20.0)
    gl.resize((16, 16))
    for planes in (5, 10, 40):
        image = gl.render(np.ones((10, 12, 14), np.float32), (2.0, 1.0, 1.0), transfer=fog, camera=Camera(-90, 90),
                          method=method, planes=planes)
        assert image[8, 8, 3] == pytest.approx(alpha, abs=TOLERANCE)


@pytest.mark.parametrize("method", ["planes3d", "stacks2d"])
def test_anisotropic_spacing_stretches_the_image(gl, method: str) -> None:
    cube = np.ones((10, 10, 10), np.uint8)
    opaque = TransferFunction(np.ones((2, 4), np.float32), low=0, high=1)
    gl.resize((64, 64))
    camera = Camera(0, 0, ortho_height=40.0)                       # from +x: y right, z up
    image = gl.render(cube, (2.0, 1.0, 1.0), transfer=opaque, camera=camera, method=method)
    covered = image[..., 3] > 0.5
    rows, cols = np.nonzero(covered.any(axis=1))[0], np.nonzero(covered.any(axis=0))[0]
    # 20 units tall and 10 wide, at 64 / 40 pixels per unit
    assert len(rows) == 32 and len(cols) == 16


def test_orientation_of_the_image(gl) -> None:
    volume = np.zeros((4, 6, 8), np.uint8)
    volume[:, 0, -1] = 255                                        # a column at y = 0, x = max
    opaque = TransferFunction(np.array([[0, 0, 0, 0], [1, 1, 1, 1]], np.float32), low=0, high=255)
    gl.resize((8, 6))
    image = gl.render(volume, transfer=opaque, camera=Camera(-90, 90, ortho_height=6.0), method="planes3d", planes=4)
    # seen from above: x to the right, y up, so the column is the bottom-right pixel
    assert image[-1, -1, 3] > 0.99 and image[..., 3].sum() == pytest.approx(image[-1, -1, 3], abs=1e-3)


def test_the_stack_follows_the_view(gl) -> None:
    volume = np.random.default_rng(0).integers(0, 256, (8, 9, 10), dtype=np.uint8)
    gl.resize((16, 16))
    handle = gl.upload(volume)
    seen = {}
    for azimuth, elevation in ((10, 10), (80, 10), (30, 75)):
        gl.render(handle, transfer=MRI, camera=Camera(azimuth, elevation), method="stacks2d")
        seen[(azimuth, elevation)] = gl.last["axis"]
    handle.release()
    assert seen == {(10, 10): "x", (80, 10): "y", (30, 75): "z"}


def test_an_uploaded_volume_renders_as_the_array_does(gl) -> None:
    volume = shepp_logan((12, 12, 12))
    gl.resize((24, 24))
    handle = gl.upload(volume, (1.0, 1.0, 1.0))
    try:
        for method in ("planes3d", "stacks2d"):
            direct = gl.render(volume, transfer="ct", method=method)
            uploaded = gl.render(handle, transfer="ct", method=method)
            np.testing.assert_array_equal(direct, uploaded)
    finally:
        handle.release()
    assert "GL_RENDERER" in gl.info and gl.device


def test_bad_arguments_are_refused(gl) -> None:
    volume = np.zeros((4, 4, 4), np.uint8)
    with pytest.raises(InvalidInputError, match="method"):
        gl.render(volume, method="raycast")
    with pytest.raises(InvalidInputError, match="planes"):
        gl.render(volume, planes=0)
    with pytest.raises(InvalidInputError, match="channels"):
        gl.render(np.zeros((4, 4, 4, 5), np.uint16))
    with pytest.raises(UnsupportedDtypeError):
        gl.render(np.zeros((4, 4, 4), np.complex64))
    with pytest.raises(InvalidInputError, match="GL_MAX_RENDERBUFFER_SIZE"):
        gl.resize((10**6, 4))
    other = gl.upload(volume)
    gl.resize((8, 8))
    assert gl.render(other).shape == (8, 8, 4)
