"""The numpy reference on cases with known answers (no GL needed)."""

from __future__ import annotations

import numpy as np
import pytest

from haarvol.render.camera import Camera
from haarvol.render.reference import composite_along_axis, render_reference, trilinear
from haarvol.render.transfer import TransferFunction, correct_opacity

# one colour, alpha 0.1 per unit, over any value: a uniform fog
FOG = TransferFunction(np.tile(np.array([[1.0, 0.5, 0.25, 0.1]], np.float32), (2, 1)), low=0.0, high=1.0, unit=1.0)
A = float(np.float32(0.1))  # the table is float32


def test_trilinear_hits_texel_centres_and_interpolates_between_them() -> None:
    data = np.random.default_rng(0).random((3, 4, 5))
    z, y, x = np.meshgrid(np.arange(3), np.arange(4), np.arange(5), indexing="ij")
    tex = np.stack([(x + 0.5) / 5, (y + 0.5) / 4, (z + 0.5) / 3], axis=-1)
    np.testing.assert_allclose(trilinear(data, tex)[..., 0], data, atol=1e-12)
    mid = np.array([[1.0 / 5, (2 + 0.5) / 4, (0 + 0.5) / 3]])   # halfway between x = 0 and x = 1
    assert trilinear(data, mid)[0, 0] == pytest.approx((data[0, 2, 0] + data[0, 2, 1]) / 2)
    edge = np.array([[0.0, 0.0, 0.0]])                                # clamp to edge
    assert trilinear(data, edge)[0, 0] == pytest.approx(data[0, 0, 0])


@pytest.mark.parametrize("method", ["planes3d", "stacks2d"])
@pytest.mark.parametrize("planes", [5, 10, 40])
def test_fog_opacity_does_not_depend_on_the_plane_count(method: str, planes: int) -> None:
    volume = np.ones((10, 12, 14), np.float32)
    spacing = (2.0, 1.0, 1.0)                                         # 20 units deep along z
    image = render_reference(volume, spacing, transfer=FOG, camera=Camera(-90, 90), size=(16, 16),
                             method=method, planes=planes)
    centre = image[8, 8]
    drawn = planes if method == "planes3d" else min(planes, 10)
    expected = correct_opacity(A, 20.0)
    assert centre[3] == pytest.approx(expected, abs=1e-12), drawn
    np.testing.assert_allclose(centre[:3], np.array([1.0, 0.5, 0.25]) * expected, atol=1e-12)


def test_oblique_rays_through_a_stack_are_corrected_for_their_length() -> None:
    volume = np.ones((20, 20, 20), np.float32)
    camera = Camera(-90, 60)                      # 30 degrees off the z axis: the z stack is drawn
    image = render_reference(volume, transfer=FOG, camera=camera, size=(33, 33), method="stacks2d")
    # the centre ray crosses all 20 z slices over a path of 20 / cos(30 deg)
    assert image[16, 16, 3] == pytest.approx(correct_opacity(A, 20.0 / np.cos(np.radians(30))), abs=1e-9)


@pytest.mark.parametrize("method", ["planes3d", "stacks2d"])
def test_axis_aligned_views_are_plain_slice_compositing(method: str) -> None:
    rng = np.random.default_rng(3)
    volume = rng.integers(0, 256, (6, 8, 10), dtype=np.uint8)
    tf = TransferFunction.from_points([(0, 0, 0, 0, 0), (1, 1, 0.8, 0.6, 0.4)], low=0, high=255)
    sp = (1.5, 1.5, 1.5)
    nz, ny, nx = volume.shape
    # fixed depths (no jitter): every sample on a voxel centre; down z: x right, y up; pixel centres on voxel centres
    top = render_reference(volume, sp, transfer=tf, camera=Camera(-90, 90, ortho_height=ny * 1.5), size=(nx, ny),
                           method=method, planes=nz, jitter=False)
    np.testing.assert_allclose(top, composite_along_axis(volume, sp, tf, axis=0)[::-1], atol=1e-12)
    # from +x: y right, z up
    side = render_reference(volume, sp, transfer=tf, camera=Camera(0, 0, ortho_height=nz * 1.5), size=(ny, nz),
                            method=method, planes=nx, jitter=False)
    np.testing.assert_allclose(side, composite_along_axis(volume, sp, tf, axis=2)[::-1], atol=1e-12)
    # from -y: x right, z up; the viewer is on the low side of y
    front = render_reference(volume, sp, transfer=tf, camera=Camera(-90, 0, ortho_height=nz * 1.5), size=(nx, nz),
                             method=method, planes=ny, jitter=False)
    np.testing.assert_allclose(front, composite_along_axis(volume, sp, tf, axis=1, towards_higher=True)[::-1],
                               atol=1e-12)
