"""pyvista: levels as ImageData (geometry shared with the VDB export), and VTK's volume
render as an independent check of haarvol.render's moderngl renderer.

The renderers are not expected to agree pixel for pixel (different samplers, VTK covers
the voxel centres' box, GL the voxel cells'); they are compared on coverage: the pixels
whose opacity exceeds 0.05. Bounds: intersection over union >= 0.97 with the numpy
silhouette of the thresholded volume on axis-aligned views, where the silhouette is
exact, and >= 0.93 between the two renderers on oblique views of the real MRI (measured
0.985-0.988 and 0.965-0.973 on llvmpipe).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import pyvista

import haarvol
from haarvol.errors import InvalidInputError
from haarvol.io.exports.levels import export
from haarvol.io.exports.openvdb import read_vdb
from haarvol.io.exports.pyvista import coverage, iou, level_geometry, render_volume, silhouette, to_pyvista
from haarvol.render.camera import Camera
from haarvol.render.gl import Renderer
from haarvol.render.transfer import TransferFunction


def test_imagedata_places_every_level_like_the_vdb(tmp_path: Path, phantom) -> None:
    store = haarvol.open(phantom.url)
    origin = (5.0, -3.0, 2.0)
    export(phantom.url, all_levels=True, vdb=tmp_path, name="p", origin=origin)
    roi = ((3, 17), (4, 25), (6, 33))
    for result in store.refine(store.request(0, roi=roi)):
        grid = to_pyvista(result, store.spacing, origin)
        nz, ny, nx = result.data.shape
        assert isinstance(grid, pyvista.ImageData) and grid.dimensions == (nx, ny, nz)
        assert grid.spacing == pytest.approx((2.0 ** result.level,) * 3)
        values = np.asarray(grid.point_data["density"])
        vdb = read_vdb(tmp_path / f"p_{phantom.levels - result.level + 1:04d}.vdb")["density"]
        for z, y, x in [(0, 0, 0), (nz - 1, 0, 0), (0, ny - 1, 0), (0, 0, nx - 1), (nz // 2, ny // 3, nx - 2)]:
            assert values[x + nx * (y + ny * z)] == result.data[z, y, x]       # VTK: x fastest
            point = np.asarray(grid.points[grid.find_closest_point(grid.points[x + nx * (y + ny * z)])])
            index = tuple(int(v) for v in (np.array(result.lo) + (z, y, x))[::-1])
            assert point == pytest.approx(vdb.index_to_world(index))           # the same world place
            assert vdb.data[tuple(np.array(result.lo) + (z, y, x))] == result.data[z, y, x]
    spacing, first = level_geometry((2.0, 1.0, 0.5), 2, (10.0, 0.0, 0.0), lo=(1, 0, 0))
    assert spacing == (8.0, 4.0, 2.0) and first == pytest.approx((10.0 + (1.5 + 4) * 2.0, 1.5, 0.75))
    rgba = to_pyvista(np.zeros((2, 3, 4, 4), np.uint8))
    assert rgba.point_data["density"].shape == (24, 4)
    with pytest.raises(InvalidInputError, match="non-empty"):
        to_pyvista(np.zeros((3, 3)))


def _blob() -> np.ndarray:
    z, y, x = np.mgrid[0:24, 0:32, 0:40]
    data = (((x - 12) / 9.0) ** 2 + ((y - 18) / 11.0) ** 2 + ((z - 10) / 7.0) ** 2 < 1).astype(np.float32)
    data[4:8, 2:6, 30:38] = 1.0   # off to one side, so that a flipped image loses it
    return data


STEP = [(0.0, 0.0), (0.45, 0.0), (0.55, 0.9), (1.0, 0.9)]


def test_pyvista_gl_and_numpy_agree_on_axis_views() -> None:
    data = _blob()
    tf = TransferFunction.from_points([(t, 1.0, 1.0, 1.0, a) for t, a in STEP], low=0.0, high=1.0)
    m = 4   # pixels per voxel
    for axis, azimuth, elevation in [(2, 0.0, 0.0), (1, 90.0, 0.0), (0, 0.0, 90.0)]:
        expected = silhouette(data, axis, 0.5)
        rows, cols = expected.shape
        size = (cols * m, rows * m)
        mask = np.kron(expected, np.ones((m, m), bool))
        with Renderer(size) as renderer:   # one renderer per size: Renderer.resize fails on llvmpipe
            gl = renderer.render(data, (1.0, 1.0, 1.0), transfer=tf,
                                 camera=Camera(azimuth=azimuth, elevation=elevation, ortho_height=rows))
        # VTK puts the point data on voxel centres: origin half a voxel in, GL's box starts at 0
        pv = render_volume(data, (1.0, 1.0, 1.0), (0.5, 0.5, 0.5), size=size, azimuth=azimuth,
                           elevation=elevation, opacity=STEP, ortho_height=rows)
        assert gl.shape == pv.shape == (rows * m, cols * m, 4)
        assert iou(coverage(pv), mask) >= 0.97, axis
        assert iou(coverage(gl), mask) >= 0.97, axis
        assert iou(coverage(pv), coverage(gl)) >= 0.97, axis
        # the bound is tight enough to see a mirrored image
        assert iou(coverage(pv), mask[:, ::-1]) < 0.9 and iou(coverage(pv), mask[::-1]) < 0.9


def test_pyvista_and_gl_agree_on_oblique_views_of_the_mri(colin) -> None:
    data = haarvol.open(colin.url).read(2).astype(np.float32)
    spacing = (4.0, 4.0, 4.0)
    threshold = 40.0
    points = [(0.0, 0.0), (threshold - 2.55, 0.0), (threshold + 2.55, 0.9), (255.0, 0.9)]
    tf = TransferFunction.from_points([(v / 255.0, 1.0, 1.0, 1.0, a) for v, a in points], low=0.0, high=255.0)
    for azimuth, elevation in [(30.0, 20.0), (120.0, -35.0)]:
        with Renderer((128, 128)) as renderer:
            gl = renderer.render(data, spacing, transfer=tf, camera=Camera(azimuth=azimuth, elevation=elevation))
        pv = render_volume(data, spacing, (2.0, 2.0, 2.0), size=(128, 128), azimuth=azimuth,
                           elevation=elevation, opacity=points)
        covered = coverage(pv)
        assert 0.2 < covered.mean() < 0.5
        assert iou(covered, coverage(gl)) >= 0.93, (azimuth, elevation)


def test_render_arguments_are_checked() -> None:
    with pytest.raises(InvalidInputError, match="alpha in"):
        render_volume(np.ones((2, 2, 2), np.float32), opacity=[(0, 0), (1, 2)])
    with pytest.raises(InvalidInputError, match="one channel"):
        render_volume(np.ones((2, 2, 2, 4), np.uint8))
    with pytest.raises(InvalidInputError, match="same shape|differ in shape"):
        iou(np.zeros((2, 2)), np.zeros((3, 3)))
