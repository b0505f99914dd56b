"""The texels, the view-aligned planes cut by the box, and the stack chosen."""

from __future__ import annotations

import numpy as np
import pytest

from haarvol.errors import InvalidInputError, UnsupportedDtypeError
from haarvol.render.camera import Camera
from haarvol.render.geometry import clip_planes, prepare, stack_axis, stack_slices, view_planes


@pytest.mark.parametrize("dtype, low, high", [(np.uint8, 0, 255), (np.int16, -1024, 3071), (np.uint16, 100, 60000),
                                               (np.int32, -30000, 30000)])
def test_integer_texels_are_exact_16_bit_offsets(dtype, low: int, high: int) -> None:
    data = np.random.default_rng(0).integers(low, high + 1, (5, 6, 7)).astype(dtype)
    p = prepare(data)
    assert p.gl_dtype == "nu2" and p.texels.dtype == np.uint16
    # what the sampler returns, mapped back: the data exactly (to float64 rounding)
    np.testing.assert_allclose(p.offset + p.scale * p.normalised(), data, rtol=0, atol=1e-9)
    assert p.value_range == (float(data.min()), float(data.max()))


def test_wide_integers_and_floats_become_float32() -> None:
    wide = np.array([0, 100_000], np.int64).repeat(4).reshape(2, 2, 2)
    assert prepare(wide).gl_dtype == "f4"
    floats = np.arange(8, dtype=np.float64).reshape(2, 2, 2)
    floats[0, 0, 0] = np.nan
    p = prepare(floats)
    assert p.gl_dtype == "f4" and np.isfinite(p.texels).all() and p.texels[0, 0, 0] == 1.0


def test_rgba_and_channel_checks() -> None:
    rgba = np.zeros((2, 3, 4, 4), np.uint8)
    rgba[..., 3] = 255
    p = prepare(rgba)
    assert p.rgba and p.components == 4 and p.normalised()[..., 3].min() == 1.0
    with pytest.raises(InvalidInputError, match="channels"):
        prepare(np.zeros((2, 2, 2, 5), np.uint16))
    with pytest.raises(UnsupportedDtypeError):
        prepare(np.zeros((2, 2, 2), np.complex64))
    with pytest.raises(InvalidInputError):
        prepare(np.zeros((2, 2, 2)), (1, 0, 1))


def test_world_box_follows_spacing_and_extent() -> None:
    p = prepare(np.zeros((4, 5, 6), np.uint8), (2.0, 1.0, 0.5))
    np.testing.assert_allclose(p.tex_extent, [3.0, 5.0, 8.0])          # xyz
    np.testing.assert_allclose(p.box, p.tex_extent)
    coarse = prepare(np.zeros((2, 3, 3), np.uint8), (4.0, 2.0, 1.0), extent=(8.0, 5.0, 3.0))
    np.testing.assert_allclose(coarse.tex_extent, [3.0, 6.0, 8.0])
    np.testing.assert_allclose(coarse.box, [3.0, 5.0, 8.0])            # odd axis: drawn at the full size


@pytest.mark.parametrize("projection", ["orthographic", "perspective"])
def test_clipped_polygons_lie_on_their_planes_and_fill_the_box(projection: str) -> None:
    box = np.array([30.0, 22.0, 14.0])
    rng = np.random.default_rng(1)
    for azimuth, elevation in rng.uniform([-180, -89], [180, 89], (6, 2)):
        frame = Camera(azimuth, elevation, projection=projection).frame(box, (64, 64))
        depths, step = view_planes(frame, box, 300)
        assert np.all(np.diff(depths) < 0)                 # back to front
        for depth in depths[::37]:
            tri = clip_planes(frame, box, np.array([depth]))
            assert len(tri) >= 1
            np.testing.assert_allclose(frame.depth(tri.reshape(-1, 3)), depth, atol=1e-9)
            assert np.all(tri >= -1e-9) and np.all(tri <= box + 1e-9)
        triangles = clip_planes(frame, box, depths)
        area = 0.5 * np.linalg.norm(np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]),
                                    axis=1)
        # the cross-sections, stacked `step` apart, make up the volume (midpoint rule)
        assert area.sum() * step == pytest.approx(np.prod(box), rel=2e-3)


def test_an_axis_aligned_plane_is_the_box_face() -> None:
    box = np.array([4.0, 6.0, 8.0])
    frame = Camera(-90, 90).frame(box, (16, 16))            # looking down z
    depths, step = view_planes(frame, box, 8)
    assert step == pytest.approx(1.0)
    tri = clip_planes(frame, box, depths[:1])
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    assert area == pytest.approx(24.0)
    np.testing.assert_allclose(tri[..., 2], 0.5)            # the farthest plane, mid-slab


def test_the_stack_facing_the_viewer_is_chosen_and_drawn_back_to_front() -> None:
    p = prepare(np.zeros((6, 8, 10), np.uint8), (1.0, 1.0, 1.0))
    assert stack_axis(Camera(10, 20).frame(p.box, (8, 8))) == 0       # mostly along x
    assert stack_axis(Camera(80, 20).frame(p.box, (8, 8))) == 1
    assert stack_axis(Camera(30, 70).frame(p.box, (8, 8))) == 2
    frame = Camera(10, 20).frame(p.box, (8, 8))                       # eye on +x: x = 0 is farthest
    slices = stack_slices(frame, p)
    assert slices.axis == 0 and list(slices.indices) == list(range(10))
    np.testing.assert_allclose(slices.positions, np.arange(10) + 0.5)
    behind = stack_slices(Camera(190, 20).frame(p.box, (8, 8)), p)     # eye on -x: x = 9 is farthest
    assert list(behind.indices) == list(range(9, -1, -1))
    few = stack_slices(frame, p, planes=4)
    assert len(few.indices) == 4 and few.step == pytest.approx(2.5)
    persp = stack_slices(Camera(10, 20, projection="perspective").frame(p.box, (8, 8)), p)
    assert list(persp.indices) == list(range(10))
    with pytest.raises(InvalidInputError):
        view_planes(frame, p.box, 0)
